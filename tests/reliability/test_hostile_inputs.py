"""Input hardening: hostile trial files, chunks and labels never crash and never store partially.

Parser level: the trial CSV reader and the chunk decoders (JSON and EXO1) either return a
result that satisfies the documented invariants or raise the documented error with a
message. HTTP level, on SQLite and PostgreSQL: PUT chunk, the CSV import and labels answer
hostile bodies with a 4xx and a message (2xx for the valid ones), never a 5xx, and after a
refused request the database holds exactly what it held before.

Examples come from hypothesis with ``derandomize=True`` (the same examples on every run) and
no example database; ``budget()`` sets how many (docs/reliability.md).
"""

from __future__ import annotations

import gzip
import json
import math
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, example, given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from sqlalchemy import func, select

from api.factories import make_device, make_recording_trial, make_subject, make_token, make_user
from exotune.core.trialio import TrialFormatError, parse_trial, read_trial
from exotune.server.api.ingest import JSON_TYPE
from exotune.server.app import create_app
from exotune.server.db.engine import transaction
from exotune.server.db.models import (
    AuditEventRow,
    LabelEditRow,
    LabelRow,
    SampleChunkRow,
    TrialRow,
    VisitSessionRow,
)
from exotune.server.errors import AppError, InvalidInputError
from exotune.server.settings import Settings

from ._inputs_support import (
    RATE_HZ,
    check_decoded,
    check_parsed,
    check_trial_error,
    check_trial_invariants,
    exo1,
    hostile_chunk_json,
    hostile_exo1,
    hostile_label_json,
    hostile_trial_bytes,
    hostile_trial_text,
)
from .conftest import budget

API = "/api/v1"
SUBJECT = "S-REL-01"
BINARY = "application/octet-stream"
TALLY: dict[str, int] = {}  # examples tried per property, for the figures in docs/reliability.md


def examples(quick: int, full: int) -> Any:
    """Hypothesis settings of a property: reproducible, bounded, no example database."""
    return hypothesis_settings(
        max_examples=budget(quick, full),
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )


def tally(name: str, *, accepted: bool | None = None) -> None:
    """Count an example (and whether it was accepted) for the figures."""
    key = name if accepted is None else f"{name}: {'accepted' if accepted else 'refused'}"
    TALLY[key] = TALLY.get(key, 0) + 1


# ---- parser level -------------------------------------------------------------------------


@examples(quick=150, full=5000)
@given(text=hostile_trial_text())
# Found by this property (fixed in core/trialio/validate.py): float64 overflow in the
# intervals, and a median interval whose reciprocal (the rate) overflows.
@example(text="time_s,thigh_angle_deg,grf\n-1e308,0,0\n1e308,0,0\n")
@example(text="time_s,thigh_angle_deg,grf\n0,0,0\n5e-324,0,0\n1e-323,0,0\n")
@example(text="time_s,thigh_angle_deg,grf\n0.5,0,0\n1.7e308,0,0\n")
@example(text="# sample_rate_hz: 1e-320\ntime_s,thigh_angle_deg,grf\n0,0,0\n1,0,0\n")
def test_trial_text_parses_to_a_valid_trial_or_a_trial_format_error(text: str) -> None:
    tally("trial text", accepted=check_parsed(text, "hostile.csv"))


@examples(quick=60, full=2000)
@given(data=hostile_trial_bytes())
def test_trial_file_reads_to_a_valid_trial_or_a_trial_format_error(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "hostile.csv"
        path.write_bytes(data)
        try:
            trial = read_trial(path)
        except TrialFormatError as exc:
            check_trial_error(exc, str(path), data.decode("utf-8", "replace"))
            tally("trial file", accepted=False)
            return
    check_trial_invariants(trial)
    tally("trial file", accepted=True)


@examples(quick=150, full=5000)
@given(body=hostile_exo1())
# Found by this property (fixed in services/chunks.py): a rate the JSON schema refuses, and
# one so small that the last sample's time is infinite.
@example(body=exo1(0.0, 1e6, [[1.0], [2.0]], None))
@example(body=exo1(0.0, 1e-300, [[1.0, 1.0], [2.0, 2.0]], None))
def test_exo1_body_decodes_to_a_valid_chunk_or_a_422(body: bytes) -> None:
    tally("EXO1 body", accepted=check_decoded(BINARY, body))


@examples(quick=150, full=5000)
@given(body=hostile_chunk_json())
# Found by this property (fixed in services/chunks.py): a finite float64 beyond float32.
@example(body=b'{"t0": 0, "sample_rate_hz": 100, "thigh_angle_deg": [1], "grf": [1e308]}')
def test_json_chunk_decodes_to_a_valid_chunk_or_a_422(body: bytes) -> None:
    tally("JSON chunk", accepted=check_decoded(JSON_TYPE, body))


# ---- HTTP level -----------------------------------------------------------------------------


@dataclass
class Server:
    """The app on a real database, a clinician's and a device's headers, the rows to count."""

    app: FastAPI
    client: TestClient
    user: dict[str, str]
    device: dict[str, str]
    trial_id: int
    session_id: int
    label_id: int

    def counts(self) -> dict[str, int]:
        with transaction(self.app.state.sessions) as s:
            out = {
                m.__tablename__: s.scalar(select(func.count()).select_from(m)) or 0
                for m in (TrialRow, SampleChunkRow, LabelRow, LabelEditRow, AuditEventRow)
            }
            out["samples"] = s.scalar(select(func.coalesce(func.sum(SampleChunkRow.n_samples), 0)))
        return out

    def send(self, method: str, path: str, **kwargs: Any) -> tuple[Any, dict[str, int]]:
        """Send a request; check it is a 2xx or a 4xx with a message; return the row deltas."""
        before = self.counts()
        response = self.client.request(method, API + path, **kwargs)
        kind = "chunk" if "/chunks/" in path else "import" if "/import" in path else "label"
        kind = kind if method != "GET" else "lookup"
        tally(f"HTTP {kind} {response.status_code}")
        after = self.counts()
        delta = {k: after[k] - before[k] for k in after if after[k] != before[k]}
        assert response.status_code < 500, response.text
        if response.status_code >= 400:
            detail = response.json()["detail"]
            assert isinstance(detail, str), response.text
            assert detail, response.text
            assert delta == {}, (response.status_code, response.text, delta)
        return response, delta


@contextmanager
def serving(settings: Settings) -> Iterator[Server]:
    """The app with a recording trial of a device, an open session of SUBJECT and a label."""
    fast = settings.model_copy(update={"ingest_max_chunks_per_s_per_device": 1e6})
    app = create_app(fast, migrate=True)
    with TestClient(app, raise_server_exceptions=False) as client:
        with transaction(app.state.sessions) as s:
            user = make_user(s, role="clinician")
            token = make_token(s, user)
            device, device_token = make_device(s)
            trial = make_recording_trial(s, device=device, user=user)
            visit = VisitSessionRow(
                subject_id=make_subject(s, code=SUBJECT).id, device_id=None, created_by=user.id
            )
            s.add(visit)
            s.flush()
            label = LabelRow(
                trial_id=trial.id,
                client_id="seed",
                mode="walk",
                pressed_t_s=1.0,
                latency_correction_s=0.0,
                t_s=1.0,
                created_by=user.id,
            )
            s.add(label)
            s.flush()
            ids = trial.id, visit.id, label.id
        yield Server(
            app,
            client,
            {"Authorization": f"Bearer {token}"},
            {"Authorization": f"Bearer {device_token}"},
            *ids,
        )


def http_examples(settings: Settings, quick: int, full: int) -> Any:
    """Fewer examples on PostgreSQL, whose requests cost more."""
    if settings.database_url is not None and "postgresql" in settings.database_url:
        quick, full = max(10, quick // 3), full // 3
    return examples(quick, full)


HUGE_IDS = [2**31, 2**63, 2**70]
# Mostly the next new seq (so that valid chunks are stored), else a re-send or a hostile seq.
SEQS = st.sampled_from(["new"] * 6 + ["resend", -1, 2**31 - 1, *HUGE_IDS])
CHUNK_BODIES = st.tuples(st.just(BINARY), hostile_exo1()) | st.tuples(
    st.sampled_from([JSON_TYPE] * 6 + ["application/json; charset=utf-8", "text/plain", ""]),
    hostile_chunk_json(),
)


def test_hostile_chunks_get_a_4xx_and_store_nothing(settings: Settings) -> None:
    with serving(settings) as server:
        stored, fresh = 0, 0
        trials = st.sampled_from([None] * 8 + [server.trial_id + 1, *HUGE_IDS])

        @http_examples(settings, quick=60, full=1500)
        @given(choice=SEQS, old=st.integers(0, 10_000), body=CHUNK_BODIES, foreign=trials)
        def check(
            choice: str | int, old: int, body: tuple[str, bytes], foreign: int | None
        ) -> None:
            nonlocal stored, fresh
            tally("chunk PUT")
            seq = (
                fresh if choice == "new" else old % max(fresh, 1) if choice == "resend" else choice
            )
            media_type, data = body
            headers = server.device | ({"Content-Type": media_type} if media_type else {})
            trial_id = server.trial_id if foreign is None else foreign
            path = f"/device/trials/{trial_id}/chunks/{seq}"
            response, delta = server.send("PUT", path, content=data, headers=headers)
            if response.status_code == 201:
                n = response.json()["n_samples"]
                assert delta == {"sample_chunks": 1, "samples": n}
                stored += n
                fresh += seq == fresh
            elif response.status_code == 200:
                assert delta == {}

        check()
        summary = server.client.get(f"{API}/trials/{server.trial_id}", headers=server.user).json()
        assert summary["sample_count"] == stored
        samples = server.client.get(f"{API}/trials/{server.trial_id}/samples", headers=server.user)
        assert None not in samples.json()["time_s"] + samples.json()["grf"]


def check_imported(server: Server, trial_id: int, data: bytes) -> None:
    """The stored samples are the file's: float32 values, times within a thousandth interval."""
    parsed = parse_trial(data.decode("utf-8-sig"), name="x.csv")
    got = server.client.get(f"{API}/trials/{trial_id}/samples", headers=server.user).json()
    assert got["n_samples"] == len(parsed)
    for column in ("thigh_angle_deg", "grf"):
        expected = getattr(parsed, column).astype(np.float32).astype(float)
        assert np.array_equal(np.array(got[column], dtype=float), expected), column
    dt_s = float(np.median(np.diff(parsed.time_s)))
    assert np.allclose(got["time_s"], parsed.time_s, rtol=1e-12, atol=1e-3 * dt_s)


FILENAMES = st.sampled_from(["trial.csv", "../../etc/passwd", "a\x00b.csv", "ü🦿.csv", "x" * 300])


def test_hostile_trial_imports_get_a_4xx_and_store_nothing(settings: Settings) -> None:
    with serving(settings) as server:

        @http_examples(settings, quick=60, full=1500)
        @given(data=hostile_trial_bytes(subject=SUBJECT), filename=FILENAMES)
        # Found by this test: a file name over the column's 255 characters (PostgreSQL 500),
        # and finite values beyond float32 stored as inf. Fixed in services/trial_import.py.
        @example(data=b"time_s,thigh_angle_deg,grf\n0,0,1\n0.01,0,0\n", filename="ü" * 300)
        @example(data=b"time_s,thigh_angle_deg,grf\n0,0,1e308\n0.01,0,0\n", filename="a.csv")
        def check(data: bytes, filename: str) -> None:
            tally("trial import")
            files = {"file": (filename, data, "text/csv")}
            path = f"/sessions/{server.session_id}/trials/import"
            response, delta = server.send("POST", path, files=files, headers=server.user)
            if response.status_code == 201:
                out = response.json()["trials"][0]
                assert delta["trials"] == 1
                assert delta["samples"] == out["sample_count"]
                assert delta.get("labels", 0) == delta.get("label_edits", 0) == out["label_count"]
                check_imported(server, out["id"], data)

        check()


def test_hostile_labels_get_a_4xx_and_store_nothing(settings: Settings) -> None:
    with serving(settings) as server:

        @http_examples(settings, quick=60, full=1500)
        @given(
            body=st.tuples(st.just(False), hostile_label_json())
            | st.tuples(st.just(True), hostile_label_json(edit=True)),
            target=st.sampled_from([None] * 8 + [0, -1, *HUGE_IDS]),
            media_type=st.sampled_from([JSON_TYPE] * 8 + ["text/plain", "application/x-www-form"]),
        )
        # Found by this test: a NUL character in client_id (PostgreSQL 500); fixed in
        # schemas/labels.py.
        @example(
            body=(False, b'{"t_s": 1, "mode": "walk", "client_id": "a\\u0000b"}'),
            target=None,
            media_type=JSON_TYPE,
        )
        def check(body: tuple[bool, bytes], target: int | None, media_type: str) -> None:
            tally("label POST/PATCH")
            edit, content = body
            headers = server.user | {"Content-Type": media_type}
            if edit:
                path = f"/labels/{server.label_id if target is None else target}"
                response, delta = server.send("PATCH", path, content=content, headers=headers)
                if response.status_code == 200:
                    assert delta in ({}, {"label_edits": 1, "audit_events": 1})  # no-op or edit
            else:
                path = f"/trials/{server.trial_id if target is None else target}/labels"
                response, delta = server.send("POST", path, content=content, headers=headers)
                if response.status_code == 201:
                    assert delta == {"labels": 1, "label_edits": 1, "audit_events": 1}
                elif response.status_code == 200:
                    assert delta == {}
            if response.status_code < 300:
                out = response.json()
                assert math.isclose(
                    out["corrected_t_s"], out["pressed_t_s"] - out["latency_correction_s"]
                )

        check()


def test_transport_abuse_gets_a_4xx_and_stores_nothing(settings: Settings) -> None:
    """Wrong content types, oversized and streamed bodies, gzip bombs, odd multipart."""
    small = settings.model_copy(update={"max_body_bytes": 64 * 1024})
    with serving(small) as server:
        valid = json.dumps(
            {"t0": 0.0, "sample_rate_hz": RATE_HZ, "thigh_angle_deg": [1.0], "grf": [2.0]}
        ).encode()
        bomb = gzip.compress(b"[" + b"0," * 20_000_000 + b"0]")  # 40 MB of JSON in ~40 kB
        csv = b"time_s,thigh_angle_deg,grf\n0,0,0\n0.01,0,0\n"
        huge = b'{"t0": 0, "grf": [' + b"1," * 40_000 + b"1]}"  # over the 64 kB limit
        chunk = f"/device/trials/{server.trial_id}/chunks/9"
        label = f"/trials/{server.trial_id}/labels"
        imports = f"/sessions/{server.session_id}/trials/import"
        js, gz = {"Content-Type": JSON_TYPE}, {"Content-Encoding": "gzip"}
        binary, form = {"Content-Type": BINARY}, {"Content-Type": "multipart/form-data"}
        parts = b'--x\r\nContent-Disposition: form-data; name="file"\r\n\r\n'  # cut short
        cut = {"Content-Type": "multipart/form-data; boundary=x"}
        cases: list[tuple[str, str, dict[str, Any], int]] = [
            ("PUT", chunk, {"content": valid, "headers": {"Content-Type": "text/csv"}}, 415),
            ("PUT", chunk, {"content": valid, "headers": form}, 415),
            ("PUT", chunk, {"content": huge, "headers": js}, 413),
            ("PUT", chunk, {"content": iter([huge[:40_000], huge[40_000:]]), "headers": js}, 413),
            ("PUT", chunk, {"content": bomb, "headers": js | gz}, 422),  # never inflated
            ("PUT", chunk, {"content": bomb, "headers": binary | gz}, 422),
            ("PUT", chunk, {"content": gzip.compress(valid), "headers": js | gz}, 422),
            ("PUT", chunk, {"content": b"", "headers": binary}, 422),
            ("PUT", chunk, {"content": b"", "headers": js}, 422),
            ("POST", label, {"data": {"t_s": "1", "mode": "walk"}}, 415),
            ("POST", label, {"content": bomb, "headers": js | gz}, 400),
            ("POST", imports, {"content": csv, "headers": {"Content-Type": "text/csv"}}, 415),
            ("POST", imports, {"files": {"other": ("a.csv", csv)}}, 422),
            ("POST", imports, {"data": {"file": csv.decode()}}, 422),
            ("POST", imports, {"files": {"file": ("a.csv", b"0," * 40_000)}}, 413),
            ("POST", imports, {"files": {"file": ("a.csv", bomb)}, "headers": gz}, 422),
            ("POST", imports, {"content": parts, "headers": cut}, 422),
            ("POST", imports, {"content": b"garbage", "headers": form}, 400),
        ]  # fmt: skip
        problems = []
        for method, path, kwargs, status in cases:
            tally("transport abuse")
            headers = (server.device if path == chunk else server.user) | kwargs.pop("headers", {})
            try:
                response, _ = server.send(method, path, headers=headers, **kwargs)
                assert response.status_code == status, response.text
            except AssertionError as exc:
                problems.append(f"{method} {path} {headers.get('Content-Type')}: {exc}")
        assert not problems, "\n".join(problems)


def test_ids_and_seqs_beyond_the_columns_get_a_422_and_gaps_stay_bounded(
    settings: Settings,
) -> None:
    """Found by the chunk property: seqs and ids past 2**31 - 1 were 500s (PostgreSQL; SQLite
    past 2**63), and one chunk at seq 2**31 - 1 made GET /trials/{id} list two billion
    missing seqs (gigabytes). Fixed in api/__init__.py (PathInt), services/common.py
    (db.base.INT_MAX) and services/sessions.py; since, a new seq may run at most
    MAX_SEQ_AHEAD past the trial's newest (services/chunk_store.py)."""
    with serving(settings) as server:
        body = {"t0": 0.0, "sample_rate_hz": RATE_HZ, "thigh_angle_deg": [1.0], "grf": [2.0]}
        top = 2**31 - 1
        for trial_id, seq in ((server.trial_id, top + 1), (top + 1, 0), (2**63, 0), (2**70, 2**70)):
            path = f"/device/trials/{trial_id}/chunks/{seq}"
            response, _ = server.send("PUT", path, json=body, headers=server.device)
            assert response.status_code == 422, response.text
        for path in (f"/trials/{2**63}/labels", f"/trials/{top + 1}/labels"):
            label = {"t_s": 1.0, "mode": "walk", "client_id": "x"}
            response, _ = server.send("POST", path, json=label, headers=server.user)
            assert response.status_code == 422, response.text
        for trial_id in (top + 1, 2**63):  # looked up by services/common.get_or_404
            response, _ = server.send("GET", f"/trials/{trial_id}", headers=server.user)
            assert response.status_code == 404, response.text
        # A seq far past the trial's newest chunk is refused (issue 17 low finding: one chunk
        # at 2**31 - 1 left a gap no device fills, and the trial unevaluable for good).
        path = f"/device/trials/{server.trial_id}/chunks/{top}"
        response, delta = server.send("PUT", path, json=body, headers=server.device)
        assert response.status_code == 422, response.text
        assert "more than 10000 past its first chunk" in response.json()["detail"]
        assert delta == {}
        path = f"/device/trials/{server.trial_id}/chunks/9999"  # the farthest a new trial takes
        response, delta = server.send("PUT", path, json=body, headers=server.device)
        assert response.status_code == 201, response.text
        trial = server.client.get(f"{API}/trials/{server.trial_id}", headers=server.user).json()
        assert trial["received_seqs"] == [{"first": 9999, "last": 9999}]
        assert trial["missing_seqs"] == list(range(9999))


@pytest.fixture(scope="module", autouse=True)
def report_tally() -> Iterator[None]:
    """Print how many examples each property tried (the figures of docs/reliability.md)."""
    yield
    print("\nhostile inputs tried:", json.dumps(TALLY, sort_keys=True))  # noqa: T201


def test_invalid_input_error_is_an_app_error() -> None:
    # The parser-level properties accept InvalidInputError only; it must be the 422 AppError.
    assert issubclass(InvalidInputError, AppError)
    assert InvalidInputError("x.").status_code == 422
