"""``exotune device conformance``: the conformance kit a device implementation is run against.

The kit is a server of its own (``exotune.conformance``, docs/device-channel.md section 7):
it serves valid and hostile documents and faults through the device channel and judges
the device by what it sees on the wire. Exit code 0 only when every check passed, 1
otherwise, 2 for a bad option.
"""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from .common import UsageError, check_exo, stderr, stdout, user_errors

_STYLE = {"PASS": "green", "FAIL": "bold red", "SKIP": "yellow"}


def _listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise UsageError(f"--listen must be HOST:PORT like 127.0.0.1:8765 (0: any), not {text!r}")
    return host, int(port)


def _say(message: str) -> None:
    stamp = datetime.now().strftime("%H:%M:%S")
    stderr.print(f"[dim]{stamp}[/] {escape(message)}", highlight=False, soft_wrap=True)


def conformance_cmd(
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Directory for what the device is provisioned with (token, server-key.pem, "
            "device.json), its state directory and device.log.",
            show_default=False,
        ),
    ],
    listen: Annotated[
        str, typer.Option("--listen", help="HOST:PORT the kit serves on (port 0: any free one).")
    ] = "127.0.0.1:0",
    public_url: Annotated[
        str | None,
        typer.Option(
            "--public-url",
            help="The URL the device is given, when it is not http://HOST:PORT of --listen "
            "(e.g. --listen 0.0.0.0:8765 --public-url http://192.168.1.20:8765).",
            show_default=False,
        ),
    ] = None,
    serial: Annotated[
        str, typer.Option("--serial", help="The device's serial under test.")
    ] = "EXO-CONFORMANCE-1",
    exo: Annotated[str, typer.Option("--exo", help="The device's model: ewalk or autonomyo.")] = (
        "ewalk"
    ),
    device_cmd: Annotated[
        str | None,
        typer.Option(
            "--device-cmd",
            help="Launch the device under test with this command (placeholders: {url} "
            "{token_file} {server_key} {serial} {exo} {state_dir} {out}); without it, start "
            "the device yourself from device.json.",
            show_default=False,
        ),
    ] = None,
    report_json: Annotated[
        Path | None,
        typer.Option(
            "--report-json", help="Also write the report as JSON here.", show_default=False
        ),
    ] = None,
    timeout_s: Annotated[
        float, typer.Option("--timeout-s", min=1.0, help="Longest wait for each device step.")
    ] = 30.0,
    start_timeout_s: Annotated[
        float,
        typer.Option(
            "--start-timeout-s", min=1.0, help="Longest wait for the device's first poll."
        ),
    ] = 60.0,
) -> None:
    """Run the conformance kit against a device: signatures, refusals, safe moment, re-sends."""
    from ..conformance.kit import KitOptions, run_kit
    from ..conformance.scenario import Timing

    with user_errors():
        host, port = _listen(listen)
        if public_url is not None and not public_url.startswith(("http://", "https://")):
            raise UsageError(f"--public-url must be an http(s) URL, not {public_url!r}")
        if not serial.strip():
            raise UsageError("--serial must not be empty")
        if device_cmd is not None:
            from ..conformance.kit import PLACEHOLDERS, device_argv

            try:
                device_argv(device_cmd, dict.fromkeys(PLACEHOLDERS, ""))
            except (KeyError, ValueError, IndexError) as exc:
                raise UsageError(f"--device-cmd: {exc!r} (placeholders: {PLACEHOLDERS})") from None
        options = KitOptions(
            host=host,
            port=port,
            out=out,
            serial=serial.strip(),
            exo_model=check_exo(exo),
            device_cmd=device_cmd,
            public_url=None if public_url is None else public_url.rstrip("/"),
            timing=Timing(timeout_s=timeout_s, start_timeout_s=start_timeout_s),
        )
        run = run_kit(options, say=_say)
    table = Table(title=f"conformance of device {options.serial}")
    for column in ("check", "result", "what", "why"):
        table.add_column(column, overflow="fold")
    for check in run.checks:
        style = _STYLE[check.status.value]
        table.add_row(
            check.id, f"[{style}]{check.status.value}[/]", check.title, escape(check.reason)
        )
    stdout.print(table)
    if report_json is not None:
        report_json.write_text(json.dumps(run.report, indent=2) + "\n", encoding="utf-8")
    passed = sum(c.status.value == "PASS" for c in run.checks)
    stdout.print(f"{passed} of {len(run.checks)} checks passed", highlight=False)
    raise typer.Exit(0 if run.passed else 1)
