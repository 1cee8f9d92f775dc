"""``exotune device run|simulate``: the device client (docs/device-channel.md, section 3).

Both run the same :class:`~exotune.device.client.DeviceClient`: ``run`` on samples from a
source (the sensor driver plugs in with ``--source py:MODULE:FACTORY``), ``simulate`` on
a simulated subject. Only configuration errors exit (code 2); a server that cannot be
reached is retried while the FSM runs on the last-known-good thresholds.

The device client (httpx, cryptography) is imported inside the functions
that use it, so that the other commands start without it.
"""

from __future__ import annotations

import importlib
import itertools
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any
from urllib.parse import urlsplit

import typer
from rich.markup import escape
from rich.table import Table

from ..core.types import DetectorConfig
from .common import UsageError, check_exo, progress, stderr, stdout, user_errors

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    from ..core.trial import Trial
    from ..device.client import DeviceClient, DeviceConfig, DeviceStatus
    from ..device.sources import SampleSource

device_app = typer.Typer(
    help="The device client that runs on the exoskeleton's computer.", no_args_is_help=True
)

ServerOpt = Annotated[
    str, typer.Option("--server", help="Base URL of the exotune server.", show_default=False)
]
TokenOpt = Annotated[
    Path,
    typer.Option(
        "--token-file", help="File holding the device's bearer token.", show_default=False
    ),
]
SerialOpt = Annotated[
    str, typer.Option("--serial", help="This device's serial (as registered).", show_default=False)
]
KeyOpt = Annotated[
    Path | None,
    typer.Option(
        "--server-key",
        help="The server's public key (PEM, from `exotune server-key` on the server) to pin. "
        "Needed unless the state directory pinned one already or --trust-on-first-use is given.",
    ),
]
TofuOpt = Annotated[
    bool,
    typer.Option(
        "--trust-on-first-use",
        help="Without --server-key, pin whatever key the server presents first (weaker: "
        "whoever answers first, a proxy in the middle included, is trusted).",
    ),
]
MqttOpt = Annotated[
    str | None, typer.Option("--mqtt", help="Also follow the desired state over MQTT (mqtt://…).")
]
#: ``--transport`` values: ``http`` is ``put``'s name from before the stream.
TRANSPORTS = ("stream", "put", "http", "mqtt")
TransportOpt = Annotated[
    str,
    typer.Option(
        "--transport",
        help="How chunks reach the server: stream (one WebSocket for every chunk, falling "
        "back to PUT when the server has none), put or http (one PUT per chunk), or mqtt "
        "(published to the broker of --mqtt, acknowledged by the server; "
        "docs/device-channel.md).",
    ),
]
ChunkOpt = Annotated[
    float, typer.Option("--chunk-s", min=0.01, max=10.0, help="Seconds of samples per chunk.")
]


def _config(
    *,
    server: str,
    token_file: Path,
    serial: str,
    exo: str,
    state_dir: Path,
    server_key: Path | None,
    trust_on_first_use: bool,
    mqtt: str | None,
    chunk_s: float,
    long_poll_s: float,
    transport: str = "stream",
) -> DeviceConfig:
    """Check the options and build the client configuration (UsageError on a bad one)."""
    from ..device.client import DeviceConfig

    parts = urlsplit(server)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise UsageError(
            f"--server must be an http(s) URL like http://127.0.0.1:8000, not {server!r}"
        )
    token = token_file.read_text(encoding="utf-8").strip()
    if not token:
        raise UsageError(f"{token_file}: the token file is empty")
    if not serial.strip():
        raise UsageError("--serial must not be empty")
    if mqtt is not None:
        mqtt_parts = urlsplit(mqtt)
        if mqtt_parts.scheme not in ("mqtt", "mqtts") or not mqtt_parts.hostname:
            # not echoed: the URL may carry the broker password
            raise UsageError(
                "--mqtt must look like mqtt://[user:password@]host:1883 or mqtts://host"
            )
    if transport not in TRANSPORTS:
        raise UsageError(  # the words before "(" as the message was before the stream
            f"--transport must be http or mqtt (or stream, the default, or put), not {transport!r}"
        )
    if transport == "mqtt" and mqtt is None:
        raise UsageError("--transport mqtt needs --mqtt URL (the broker chunks are sent to)")
    exo_model = check_exo(exo)
    key = _trust_anchor(server_key, state_dir, trust_on_first_use=trust_on_first_use)
    return DeviceConfig(
        server_url=server.rstrip("/"),
        token=token,
        serial=serial.strip(),
        exo_model=exo_model,
        state_dir=state_dir,
        server_key=key,
        trust_on_first_use=trust_on_first_use,
        mqtt_url=mqtt,
        upload_transport=transport,
        chunk_s=chunk_s,
        long_poll_s=long_poll_s,
    )


def _trust_anchor(
    server_key: Path | None, state_dir: Path, *, trust_on_first_use: bool
) -> Ed25519PublicKey | None:
    """The provisioned key, or None when the state directory pins one or TOFU is chosen.

    A device that would pin whatever key answers first is refused unless that is asked for:
    a proxy at first contact could otherwise sign thresholds the device then applies.
    """
    from ..device.state import StateDir, load_public_key

    if server_key is not None:
        try:
            return load_public_key(server_key.read_bytes())
        except (OSError, ValueError) as exc:
            raise UsageError(f"{server_key}: {exc}") from None
    if trust_on_first_use:
        return None
    try:
        pinned = StateDir(state_dir).pinned_key() if state_dir.is_dir() else None
    except ValueError as exc:
        raise UsageError(f"{state_dir}: the pinned server key cannot be read ({exc})") from None
    if pinned is None:
        raise UsageError(
            "no server key to verify thresholds with: pass --server-key FILE (on the server: "
            "`exotune server-key --out server-key.pem`), or --trust-on-first-use to pin the "
            "key the server presents first (weaker)"
        )
    return None


def _say(message: str) -> None:
    stamp = datetime.now().strftime("%H:%M:%S")
    stderr.print(f"[dim]{stamp}[/] {escape(message)}", highlight=False, soft_wrap=True)


def _status_line(status: DeviceStatus) -> str:
    from ..device.document import DEFAULTS_VERSION

    server = "server ok" if status.server_problem is None else "server unreachable"
    applied = (
        "Table I"
        if status.applied_version in (None, DEFAULTS_VERSION)
        else f"v{status.applied_version}"
    )
    pending = "" if status.pending_version is None else f" (v{status.pending_version} pending)"
    trial = (
        "no trial"
        if status.streaming_trial_id is None
        else f"streaming trial {status.streaming_trial_id}"
    )
    clock = (
        "clock ?"
        if status.clock_offset_s is None
        else f"clock {status.clock_offset_s:+.3f} s (rtt {1000 * (status.clock_rtt_s or 0):.0f} ms)"
    )
    return (
        f"{server}; thresholds {applied}{pending}; {status.mode.value}; {trial}; "
        f"{status.samples_fed} samples; spool {status.spooled}, acknowledged "
        f"{status.acknowledged}, dead letters {status.dead_letters}; {clock}"
    )


def _summary(status: DeviceStatus, extra: dict[str, Any]) -> Table:
    from ..device.document import DEFAULTS_VERSION

    table = Table(title="device client", show_header=False)
    table.add_column("what")
    table.add_column("value")
    rows: dict[str, Any] = {
        "thresholds in force": "Table I defaults"
        if status.applied_version is None
        else "Table I defaults (the subject has no approved set)"
        if status.applied_version == DEFAULTS_VERSION
        else f"v{status.applied_version} ({(status.applied_hash or '')[:12]}…)",
        "pending": status.pending_version,
        "last rejection": status.last_rejection,
        "server": status.server_problem or "reachable",
        "clock offset (s)": None
        if status.clock_offset_s is None
        else f"{status.clock_offset_s:+.4f}",
        "samples through the FSM": status.samples_fed,
        "chunks acknowledged": status.acknowledged,
        "chunks still spooled": status.spooled,
        "dead letters": status.dead_letters,
        **extra,
    }
    for name, value in rows.items():
        table.add_row(name, "—" if value is None else escape(str(value)))
    return table


def _wait_for_twin(client: DeviceClient, timeout_s: float) -> None:
    """Give the first twin answer (and the clock) a moment before samples flow."""
    from ..device.client import NOT_CONTACTED

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = client.status()
        if status.server_problem is None and (
            status.desired_trial_id is None or status.clock_offset_s is not None
        ):
            return
        if status.server_problem not in (None, NOT_CONTACTED):
            return  # unreachable: carry on with last-known-good, the client keeps trying
        time.sleep(0.05)


@dataclass
class _Feed:
    """Counters of the sample loop."""

    trials: list[dict[str, Any]] = field(default_factory=list)
    last_mode: Any = None

    def on_trial(self, index: int, trial: Trial) -> None:
        self.trials.append({"trial": trial.name or f"#{index + 1}", "samples": 0, "switches": 0})


def _pump(
    client: DeviceClient,
    source: SampleSource,
    feed: _Feed,
    *,
    status_every_s: float,
    on_sample: Callable[[], object] | None = None,
) -> None:
    """Feed the source's samples to the client until it ends or Ctrl-C; print status lines."""
    stop = threading.Event()

    def print_status() -> None:
        while not stop.wait(status_every_s):
            _say(_status_line(client.status()))

    if status_every_s > 0:
        threading.Thread(target=print_status, name="exotune-status", daemon=True).start()
    try:
        for sample in source.samples(stop):
            mode = client.feed(sample)
            if feed.trials:
                row = feed.trials[-1]
                row["samples"] += 1
                if feed.last_mode is not None and mode is not feed.last_mode:
                    row["switches"] += 1
            feed.last_mode = mode
            if on_sample is not None:
                on_sample()
    except KeyboardInterrupt:
        _say("interrupted: stopping (spooled chunks are kept for the next start)")
    finally:
        stop.set()


def _interrupt_on_sigterm() -> None:
    """Let SIGTERM (systemd stopping the service) stop as Ctrl-C does: cleanly."""

    def handler(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def _load_source(spec: str, *, exo: str, seed: int) -> SampleSource:
    """``none``, ``sim:typical|outlier``, ``csv:FILE`` or ``py:MODULE:FACTORY``."""
    from ..core import trialio  # the numeric stack: imported on use (cli/common.py)
    from ..core.events import grf_reference_level
    from ..device.sources import NoSource, TrialSource, simulated_source

    kind, _, rest = spec.partition(":")
    if kind == "none" and not rest:
        return NoSource()
    if kind == "sim" and rest in ("typical", "outlier"):
        return simulated_source(
            profile=rest, exo_model=exo, seed=seed, n_trials=None, realtime=True
        )
    if kind == "csv" and rest:
        trial = trialio.read_trial(Path(rest))
        reference = grf_reference_level(trial.grf, DetectorConfig())
        return TrialSource(
            itertools.repeat(trial),
            sample_rate_hz=trial.sample_rate_hz,
            grf_reference=reference,
            realtime=True,
        )
    if kind == "py" and ":" in rest:
        module_name, _, factory_name = rest.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), factory_name)
        except (ImportError, AttributeError) as exc:
            raise UsageError(f"--source {spec}: {exc}") from None
        source: SampleSource = factory()
        return source
    raise UsageError(
        "--source must be none, sim:typical, sim:outlier, csv:FILE or py:MODULE:FACTORY, "
        f"not {spec!r}"
    )


def _calibration(spec: str, source: SampleSource, given: float | None) -> float | None:
    """The GRF calibration: ``--grf-reference``, else the source's; None with no sensor."""
    from ..device.sources import NoSource

    if given is not None:
        if not given > 0:
            raise UsageError(
                "--grf-reference must be above 0: it is the force sensor's loaded level"
            )
        return given
    if isinstance(source, NoSource):
        return None  # no sensor, no samples: nothing to calibrate
    reference = source.grf_reference
    if reference is None or not reference > 0:
        raise UsageError(
            f"--source {spec} has no GRF calibration, and the heel-strike detector needs one "
            "(its thresholds are fractions of the force sensor's loaded level): pass "
            "--grf-reference LEVEL in the sensor's units, e.g. the 95th percentile of its "
            "signal over a few strides of walking"
        )
    return reference


@device_app.command("run")
def run(
    server: ServerOpt,
    token_file: TokenOpt,
    spool: Annotated[
        Path,
        typer.Option(
            "--spool",
            help="State directory: spool, pinned key, last-known-good.",
            show_default=False,
        ),
    ],
    serial: SerialOpt,
    exo: Annotated[str, typer.Option("--exo", help="This device's model: ewalk or autonomyo.")],
    server_key: KeyOpt = None,
    trust_on_first_use: TofuOpt = False,
    mqtt: MqttOpt = None,
    transport: TransportOpt = "stream",
    source: Annotated[
        str,
        typer.Option(
            "--source",
            help="Samples: none, sim:typical|outlier, csv:FILE, or py:MODULE:FACTORY "
            "(the sensor driver).",
        ),
    ] = "none",
    grf_reference: Annotated[
        float | None,
        typer.Option(
            "--grf-reference",
            help="GRF calibration (loaded level, sensor units), for a source without its "
            "own; --source none needs none.",
        ),
    ] = None,
    chunk_s: ChunkOpt = 0.1,
    status_every_s: Annotated[float, typer.Option("--status-every-s", min=0.0)] = 10.0,
) -> None:
    """Run the device client: follow the twin, apply approved thresholds, stream samples."""
    from ..device.client import DeviceClient

    with user_errors():
        config = _config(
            server=server,
            token_file=token_file,
            serial=serial,
            exo=exo,
            state_dir=spool,
            server_key=server_key,
            trust_on_first_use=trust_on_first_use,
            mqtt=mqtt,
            chunk_s=chunk_s,
            long_poll_s=30.0,
            transport=transport,
        )
        sample_source = _load_source(source, exo=config.exo_model, seed=0)
        reference = _calibration(source, sample_source, grf_reference)
        client = DeviceClient(
            config,
            sample_rate_hz=sample_source.sample_rate_hz,
            grf_reference=reference,
            on_event=_say,
        )
        client.start()
    feed = _Feed()
    _interrupt_on_sigterm()
    try:
        _pump(client, sample_source, feed, status_every_s=status_every_s)
    finally:
        status = client.status()
        client.stop()
    stdout.print(_summary(status, {}))


def _simulated_profile(subject: str | None, subject_profile: str | None) -> str:
    """The simulated subject's profile, or with ``--subject`` its cohort's."""
    if subject is None:
        profile = subject_profile or "typical"
        if profile not in ("typical", "outlier"):
            raise UsageError(f"--subject-profile must be typical or outlier, not {profile!r}")
        return profile
    profile = subject_profile or "mixed"
    if profile not in ("typical", "outlier", "mixed"):
        raise UsageError(
            f"--subject-profile (the cohort of --subject) must be typical, outlier or mixed, "
            f"not {profile!r}"
        )
    return profile


@device_app.command("simulate")
def simulate(
    server: ServerOpt,
    token_file: TokenOpt,
    serial: SerialOpt,
    state: Annotated[
        Path,
        typer.Option(
            "--state",
            help="State directory: spool, pinned key, last-known-good.",
            show_default=False,
        ),
    ],
    subject: Annotated[
        str | None,
        typer.Option(
            "--subject",
            help="Walk this subject of the simulated cohort of --seed and --subject-profile "
            "(SIM-004 after `serve --demo`: seed 0, mixed), in new trials.",
            show_default=False,
        ),
    ] = None,
    subject_profile: Annotated[
        str | None,
        typer.Option(
            "--subject-profile",
            help="typical or outlier (default typical); with --subject the cohort's profile: "
            "typical, outlier or mixed (default mixed).",
            show_default=False,
        ),
    ] = None,
    exo: Annotated[str, typer.Option("--exo", help="The simulated device's model.")] = "ewalk",
    realtime: Annotated[
        bool, typer.Option("--realtime", help="Pace samples at the sample rate (else: at once).")
    ] = False,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    clock_offset_s: Annotated[
        float,
        typer.Option("--clock-offset-s", help="Error of the simulated device's own clock (s)."),
    ] = 0.0,
    trials: Annotated[
        int, typer.Option("--trials", min=0, help="Protocol trials to walk (0: until Ctrl-C).")
    ] = 1,
    server_key: KeyOpt = None,
    trust_on_first_use: TofuOpt = False,
    mqtt: MqttOpt = None,
    transport: TransportOpt = "stream",
    chunk_s: ChunkOpt = 0.1,
    drain_timeout_s: Annotated[
        float, typer.Option("--drain-timeout-s", min=0.0, help="Wait for the spool to empty.")
    ] = 60.0,
    status_every_s: Annotated[float, typer.Option("--status-every-s", min=0.0)] = 5.0,
) -> None:
    """Walk a simulated subject through the client and online FSM, streaming active trials."""
    from ..device.client import DeviceClient
    from ..device.sources import simulated_source

    with user_errors():
        profile = _simulated_profile(subject, subject_profile)
        config = _config(
            server=server,
            token_file=token_file,
            serial=serial,
            exo=exo,
            state_dir=state,
            server_key=server_key,
            trust_on_first_use=trust_on_first_use,
            mqtt=mqtt,
            chunk_s=chunk_s,
            long_poll_s=30.0,
            transport=transport,
        )

        def local_clock() -> float:
            return time.time() + clock_offset_s

        feed = _Feed()
        try:
            source = simulated_source(
                profile=profile,
                exo_model=config.exo_model,
                seed=seed,
                n_trials=trials or None,
                realtime=realtime,
                local_clock=local_clock,
                on_trial=feed.on_trial,
                subject_code=subject,
            )
        except ValueError as exc:
            raise UsageError(f"--subject: {exc}") from None
        client = DeviceClient(
            config,
            sample_rate_hz=source.sample_rate_hz,
            grf_reference=source.grf_reference,
            local_clock=local_clock,
            on_event=_say,
        )
        client.start()
    _interrupt_on_sigterm()
    try:
        _wait_for_twin(client, timeout_s=10.0)
        with progress(realtime or not trials) as bar:
            task = bar.add_task("walking", total=None)
            _pump(
                client,
                source,
                feed,
                status_every_s=status_every_s if realtime else 0.0,
                on_sample=lambda: bar.advance(task),
            )
        drained = client.flush(drain_timeout_s)
        if not drained:
            _say(f"the spool did not empty within {drain_timeout_s:g} s; it is kept on disk")
    except KeyboardInterrupt:  # before the walk (waiting for the twin) or while draining
        _say("interrupted: stopping (spooled chunks are kept for the next start)")
    finally:
        status = client.status()
        client.stop()
    extra: dict[str, Any] = {
        f"trial {row['trial']}": f"{row['samples']} samples, {row['switches']} mode switches"
        for row in feed.trials
    }
    extra["samples discarded after a stop"] = client.discarded_samples
    stdout.print(_summary(status, extra))
