"""Benchmark: a device's chunk → drawn on the live page (target p95 < 150 ms).

Starts ``exotune serve`` (one uvicorn process, embedded SQLite in a temporary data
directory), creates an admin with ``exotune users create``, then through the API a subject
and a device. The Debian chromium (Playwright, headless, never a downloaded browser) logs in
as that admin, opens the live page and starts a trial there, exactly as an observer does; the
page opens the trial's WebSocket. This script then plays the device: it PUTs chunks of a
simulated subject's samples (``PUT /api/v1/device/trials/{id}/chunks/{seq}``, JSON body)
one after the other at a fixed rate, as the device client streams them.

For each chunk, **latency** = the time the page recorded it drawn
(``window.exotuneLive.drawnAt[seq]``: ``performance.timeOrigin + performance.now()`` right
after the Plotly frame that drew it) − ``time.time()`` just before the PUT. Both are the
machine's clock in ms since the epoch; the script checks the agreement of the two clocks
before and after the run and reports it. The latency includes the upload (parse, check,
store, commit), the server's fan-out to the socket, the browser's parsing, the wait for the
next animation frame (the page draws at most once per frame) and the Plotly redraw of the
30 s window.

``.venv/bin/python benchmarks/bench_live_latency.py`` (``--quick`` for a short run). Results,
with the machine they ran on, go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from exotune.core.sim import draw_subject, simulate_trial
from live_server import running_server
from machine import cpu_model

API = "/api/v1"
ADMIN_EMAIL = "bench-admin@clinic.example"
ADMIN_PASSWORD = "quiet orchard lantern"
TARGET_P95_MS = 150.0
WARMUP_CHUNKS = 5  # the first frames also build the plot: not measured
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-sync",
                 "--disable-background-networking", "--disable-component-update"]  # fmt: skip
MODE_NAMES = ["walk", "sit", "stair_ascent", "stair_descent"]


def _ok(response: httpx.Response) -> Any:
    if response.status_code >= 300:
        raise SystemExit(f"{response.request.method} {response.request.url}: {response.text}")
    return response.json()


def setup(url: str) -> tuple[int, int, str]:
    """A subject and a device through the API; returns (subject id, device id, token)."""
    with httpx.Client(base_url=url + API, timeout=30) as api:
        token = _ok(
            api.post("/auth/token", data={"username": ADMIN_EMAIL, "password": ADMIN_PASSWORD})
        )["access_token"]
        api.headers["Authorization"] = f"Bearer {token}"
        subject = _ok(api.post("/subjects", json={"code": "S-LIVE-BENCH", "exo_model": "ewalk"}))
        device = _ok(api.post("/devices", json={"serial": "EW-LIVE-1", "exo_model": "ewalk"}))
    return subject["id"], device["id"], device["token"]


def samples(n_total: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray, list[str | None]]:
    """θ, GRF and a mode per sample of a simulated subject (repeated to ``n_total``)."""
    rng = np.random.default_rng(0)
    subject = draw_subject(rng, code="SIM-000", exo_model="ewalk", profile="typical")
    trial = simulate_trial(subject, rng, sample_rate_hz=rate_hz, trial_index=1).trial
    reps = -(-n_total // len(trial.time_s))
    theta = np.tile(trial.thigh_angle_deg, reps)[:n_total]
    grf = np.tile(trial.grf, reps)[:n_total]
    modes = [MODE_NAMES[int(c)] if c >= 0 else None for c in np.tile(trial.mode, reps)[:n_total]]
    return theta, grf, modes


def clock_check(page: Any) -> tuple[float, float]:
    """(browser clock − this clock, half the round trip) in ms, from the best of 5."""
    best: tuple[float, float] | None = None
    for _ in range(5):
        before = time.time() * 1000
        browser = page.evaluate("() => performance.timeOrigin + performance.now()")
        after = time.time() * 1000
        offset, half = browser - (before + after) / 2, (after - before) / 2
        if best is None or half < best[1]:
            best = (offset, half)
    assert best is not None
    return best


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run(n_chunks: int, chunk_samples: int, chunks_per_s: float) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    rate_hz = chunk_samples * chunks_per_s
    theta, grf, modes = samples((n_chunks + WARMUP_CHUNKS) * chunk_samples, rate_hz)
    data_dir = Path(tempfile.mkdtemp(prefix="exotune-bench-live-"))
    try:
        with running_server(data_dir, os.environ, admin=(ADMIN_EMAIL, ADMIN_PASSWORD)) as (url, _):
            subject_id, device_id, device_token = setup(url)
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(
                    executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
                )
                page = browser.new_page(viewport={"width": 1366, "height": 900}, base_url=url)
                page.goto("/#/login")
                page.fill('[data-hook="login-email"]', ADMIN_EMAIL)
                page.fill('[data-hook="login-password"]', ADMIN_PASSWORD)
                page.click('[data-hook="login-submit"]')
                page.wait_for_selector('[data-hook="whoami"]')
                page.goto(f"/#/live?subject={subject_id}&device={device_id}")
                page.wait_for_selector('main[data-ready="live"]')
                page.click('[data-hook="live-start"]')
                page.wait_for_selector('[data-hook="live-trial"][data-status="recording"]')
                page.wait_for_selector('[data-hook="live-status-ws"][data-state="open"]')
                trial_id = int(page.get_attribute('[data-hook="live-trial"]', "data-trial-id"))
                skew_before = clock_check(page)
                sent_ms: dict[int, float] = {}
                put_ms: list[float] = []
                load_before = os.getloadavg()
                with httpx.Client(
                    base_url=url + API,
                    headers={"Authorization": f"Bearer {device_token}"},
                    timeout=30,
                ) as device:
                    start = time.monotonic()
                    for seq in range(n_chunks + WARMUP_CHUNKS):
                        pause = start + seq / chunks_per_s - time.monotonic()
                        if pause > 0:
                            time.sleep(pause)
                        part = slice(seq * chunk_samples, (seq + 1) * chunk_samples)
                        body = {
                            "t0": time.time(),
                            "sample_rate_hz": rate_hz,
                            "thigh_angle_deg": theta[part].round(3).tolist(),
                            "grf": grf[part].round(3).tolist(),
                            "fsm_mode": modes[part],
                        }
                        sent = time.time() * 1000
                        response = device.put(f"/device/trials/{trial_id}/chunks/{seq}", json=body)
                        put_ms.append(time.time() * 1000 - sent)
                        if response.status_code != 201:
                            raise SystemExit(f"chunk {seq}: {response.status_code} {response.text}")
                        sent_ms[seq] = sent
                last = n_chunks + WARMUP_CHUNKS - 1
                page.wait_for_function(
                    f"() => window.exotuneLive && window.exotuneLive.lastDrawnSeq >= {last}",
                    timeout=30_000,
                )
                load_after = os.getloadavg()
                drawn = page.evaluate("() => window.exotuneLive.drawnAt")
                received = page.evaluate("() => window.exotuneLive.receivedAt")
                frames = page.evaluate("() => window.exotuneLive.frameMs")
                skew_after = clock_check(page)
                version = browser.version
                browser.close()
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)
    measured = range(WARMUP_CHUNKS, n_chunks + WARMUP_CHUNKS)
    missing = [seq for seq in measured if str(seq) not in drawn]
    latency = [drawn[str(seq)] - sent_ms[seq] for seq in measured if str(seq) in drawn]
    arrived = [received[str(seq)] - sent_ms[seq] for seq in measured if str(seq) in received]
    page_ms = [drawn[k] - received[k] for k in map(str, measured) if k in drawn and k in received]
    return {
        "chunks": n_chunks,
        "chunk_samples": chunk_samples,
        "chunks_per_s": chunks_per_s,
        "sample_rate_hz": rate_hz,
        "latency_ms": latency,
        "put_ms": put_ms[WARMUP_CHUNKS:],
        "arrived_ms": arrived,
        "page_ms": page_ms,
        "frame_ms": frames[WARMUP_CHUNKS:],
        "missing": missing,
        "skew_ms": (skew_before, skew_after),
        "load": (load_before, load_after),
        "chromium": version,
    }


def report(result: dict[str, Any]) -> bool:
    latency, put = result["latency_ms"], result["put_ms"]
    print(f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, Chromium {result['chromium']}")  # fmt: skip
    (s0, h0), (s1, h1) = result["skew_ms"]
    print(f"clock check (browser − script): {s0:+.2f} ± {h0:.2f} ms before, "
          f"{s1:+.2f} ± {h1:.2f} ms after")  # fmt: skip
    load = result["load"]
    print(f"load average (1 min): {load[0][0]:.2f} before, {load[1][0]:.2f} after")
    print(f"{result['chunks']} chunks of {result['chunk_samples']} samples at "
          f"{result['chunks_per_s']:g} chunks/s ({result['sample_rate_hz']:g} Hz), "
          f"after {WARMUP_CHUNKS} warm-up chunks; not drawn: {len(result['missing'])}")  # fmt: skip
    rows = [
        ("PUT round trip (device's view)", put),
        ("PUT → message at the page", result["arrived_ms"]),
        ("message → drawn (frame + redraw)", result["page_ms"]),
        ("  of which the redraw (per frame)", result["frame_ms"]),
        ("PUT → drawn (the latency)", latency),
    ]
    print(f"{'measure (ms)':<32} {'p50':>7} {'p95':>7} {'p99':>7} {'max':>7} {'mean':>7}")
    for name, values in rows:
        cells = [percentile(values, q) for q in (50, 95, 99)] + [max(values)]
        cells.append(statistics.fmean(values))
        print(f"{name:<32} " + " ".join(f"{c:7.1f}" for c in cells))
    p95 = percentile(latency, 95)
    met = p95 < TARGET_P95_MS and not result["missing"]
    print(f"target p95 < {TARGET_P95_MS:.0f} ms: {'met' if met else 'NOT met'} (p95 {p95:.1f} ms)")
    return met


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="50 chunks instead of 200")
    parser.add_argument("--chunks", type=int, default=None, help="chunks to measure")
    parser.add_argument("--chunk-samples", type=int, default=50, help="samples per chunk")
    parser.add_argument("--chunks-per-s", type=float, default=10.0, help="upload rate")
    args = parser.parse_args()
    n_chunks = args.chunks or (50 if args.quick else 200)
    result = run(n_chunks, args.chunk_samples, args.chunks_per_s)
    sys.exit(0 if report(result) else 1)


if __name__ == "__main__":
    main()
