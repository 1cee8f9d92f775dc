"""``exotune serve --demo``: seed an empty database once with simulated subjects and accounts.

A newcomer sees real content at once: four simulated subjects (two typical, two
outliers whose transitions the default thresholds miss), each with one session of
five imported trials whose ground-truth modes became labels, two registered devices,
an admin, a clinician and an observer account, and a queued BO tuning job for the
first outlier subject whose transitions tuning can fix (for the pair
its simulated outlier kind gets wrong), which the server runs as soon as it starts (its result is a
*proposed* threshold set waiting for the clinician's approval; the admin account started the
job, since who proposes a set does not sign it unless EXOTUNE_ALLOW_SELF_APPROVAL is set).

That outlier's session is the only one left open (on EXO-DEMO-2, whose twin follows it;
EXO-DEMO-1 is free, so a first live trial asks to end no one's session). It holds a finished
personalization run (docs/personalization.md): three steps over its first two, three and four
trials, each a real tuning job run by the job runner while ``--demo`` seeds (a few seconds), BO
going on from the step before, ended when its budget was spent. Its candidate did not train on
the fifth trial: the scoreboard proves it there.

Everything goes through the same services as the API (audit entries included), in
one transaction: the database is seeded completely or not at all. The data are
simulated and say so (``source: simulated`` in every trial's metadata and the
subjects' notes).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from ..core.sim import simulate_cohort
from ..core.trialio import format_trial
from .db.engine import transaction
from .db.models import UserRow
from .jobs.runner import run_job
from .schemas.common import ExoModel
from .schemas.devices import DeviceCreate
from .schemas.jobs import TuningJobCreate
from .schemas.personalization import RunCreate
from .schemas.subjects import SubjectCreate
from .schemas.trials import SessionCreate
from .services.devices import create_device
from .services.jobs import create_job
from .services.passwords import random_password
from .services.personalization import start_run
from .services.personalization_steps import queue_step
from .services.sessions import create_session, end_session
from .services.subjects import create_subject
from .services.trial_import import import_trial
from .services.users import create_user
from .settings import Settings

ACCOUNTS_FILE = "demo-accounts.txt"
ROLES = ("admin", "clinician", "observer")
DEMO_EXO: ExoModel = "ewalk"
DEMO_SUBJECTS = 4
DEMO_SEED = 0
ACTOR = "system:demo"
#: The pair each simulated outlier kind gets wrong with the default thresholds (docs/accuracy.md).
#: The demo's finished run: BO evaluations per step and per pair over its three steps.
RUN_STEP_ITERATIONS = 6
RUN_STEPS = 3
PAIR_OF_KIND = {
    "low_stair_flexion": "W-SA",
    "small_step_descent": "W-SD",
    "slow_sit": "W-S",
}  # "misaligned" subjects need the misalignment mapping more than new thresholds


@dataclass(frozen=True)
class DemoAccount:
    """One seeded login."""

    role: str
    email: str
    password: str


@dataclass(frozen=True)
class DemoSeed:
    """What ``--demo`` did: ``accounts`` is empty when nothing was seeded."""

    seeded: bool
    accounts: tuple[DemoAccount, ...]
    subjects: tuple[str, ...]
    message: str
    accounts_file: Path


def _email(role: str) -> str:
    return f"{role}@demo.exotune.invalid"


def _write_accounts(path: Path, accounts: tuple[DemoAccount, ...]) -> None:
    """The demo passwords, readable by the owner only (a later ``--demo`` points here)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# exotune demo accounts (demo data only; create real accounts for real use)"]
    lines += [f"{a.role:<10} {a.email:<32} {a.password}" for a in accounts]
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w", encoding="utf-8") as handle:
        handle.write("\n".join(lines) + "\n")


@dataclass(frozen=True)
class _Outlier:
    """The first outlier subject tuning can help: its pair, session and trials."""

    subject_id: int
    pair: str
    session_id: int
    trial_ids: tuple[int, ...]


def _seed(session: Session) -> tuple[tuple[DemoAccount, ...], tuple[str, ...], list[int]]:
    """Seed everything; return the accounts, the subject codes and the run's step jobs."""
    accounts = tuple(DemoAccount(r, _email(r), random_password(email=_email(r))) for r in ROLES)
    users = {
        a.role: create_user(session, email=a.email, role=a.role, password=a.password, actor=ACTOR)
        for a in accounts
    }
    clinician = users["clinician"]
    devices = [
        create_device(
            session, device_in=DeviceCreate(serial=f"EXO-DEMO-{n}", exo_model=DEMO_EXO), actor=ACTOR
        )[0]
        for n in (1, 2)
    ]
    codes: list[str] = []
    outlier: _Outlier | None = None
    held: set[int] = set()  # the device ids in an open session
    cohort = simulate_cohort(DEMO_SUBJECTS, seed=DEMO_SEED, exo_model=DEMO_EXO, profile="mixed")
    for index, (params, sims) in enumerate(cohort):
        meta = sims[0].trial.metadata
        kind = meta.get("profile", "typical")
        if meta.get("outlier_kind"):
            kind += f", {meta['outlier_kind']}"
        subject = create_subject(
            session,
            subject_in=SubjectCreate(
                code=params.code,
                exo_model=DEMO_EXO,
                notes=f"Simulated demo subject ({kind}); not a real person.",
            ),
            actor=ACTOR,
        )
        free = [d for d in devices if d.id not in held]
        visit = create_session(
            session,
            session_in=SessionCreate(subject_id=subject.id, device_id=free[index % len(free)].id),
            user_id=clinician.id,
            actor=ACTOR,
        )
        trial_ids = []
        for number, sim in enumerate(sims, start=1):
            trial = import_trial(
                session,
                session_id=visit.id,
                data=format_trial(sim.trial).encode("utf-8"),
                filename=f"{params.code}-trial{number}.csv",
                user_id=clinician.id,
                actor=ACTOR,
            )
            trial_ids.append(trial.id)
        if outlier is None and meta.get("outlier_kind") in PAIR_OF_KIND:
            # Its session stays open for the demo's personalization run (the device twin
            # follows it); every other session ends, so the other device is free for the
            # first live trial (it asks to end no one's session).
            pair = PAIR_OF_KIND[meta["outlier_kind"]]
            outlier = _Outlier(subject.id, pair, visit.id, tuple(trial_ids))
            held.add(free[index % len(free)].id)
        else:
            end_session(session, session_id=visit.id, actor=ACTOR)
        codes.append(params.code)
    steps: list[int] = []
    if outlier is not None:
        create_job(
            session,
            subject_id=outlier.subject_id,
            job_in=TuningJobCreate(method="bo", pair=outlier.pair, iterations=30, seed=DEMO_SEED),
            user=users["admin"],  # the clinician signs its result: not who started it (four eyes)
        )
        steps = _finished_run_steps(session, outlier, users["admin"])
    return accounts, tuple(codes), steps


def _finished_run_steps(session: Session, outlier: _Outlier, admin: UserRow) -> list[int]:
    """Start the demo's run and queue its steps over the first 2, 3, 4 trials; their job ids.

    Started by the admin, so that the clinician may sign its candidate (four eyes); no step
    comes by itself (quiet time an hour), and the last one spends the budget, ending the run.
    """
    run = start_run(
        session,
        session_id=outlier.session_id,
        run_in=RunCreate(
            pairs=[outlier.pair],
            budget_per_pair=RUN_STEPS * RUN_STEP_ITERATIONS,
            step_iterations=RUN_STEP_ITERATIONS,
            quiet_s=3600.0,
        ),
        user=admin,
    )
    trials = list(outlier.trial_ids)
    return [queue_step(session, run, trials[: 2 + k]).id for k in range(RUN_STEPS)]


def _read_accounts(path: Path) -> tuple[DemoAccount, ...]:
    rows = [line.split() for line in path.read_text(encoding="utf-8").splitlines()]
    return tuple(DemoAccount(*row) for row in rows if len(row) == 3 and not row[0].startswith("#"))


def seed_demo(settings: Settings, sessions: sessionmaker[Session]) -> DemoSeed:
    """Seed an empty database once; later calls return the accounts seeded then."""
    accounts_file = settings.data_dir / ACCOUNTS_FILE
    with transaction(sessions) as session:
        if session.scalar(select(func.count()).select_from(UserRow)):
            if accounts_file.exists():
                message = f"demo data seeded earlier; accounts from {accounts_file}"
                return DemoSeed(False, _read_accounts(accounts_file), (), message, accounts_file)
            message = "the database already has user accounts, so --demo seeded nothing"
            return DemoSeed(False, (), (), message, accounts_file)
        accounts, codes, steps = _seed(session)
        # Written before the commit: if the commit fails, the next --demo seeds (and writes) again.
        _write_accounts(accounts_file, accounts)
    # The run's steps, one after another by the job runner (each continues the one before);
    # one interrupted here stays queued, and the server runs it when it starts.
    for job_id in steps:
        run_job(settings.model_copy(update={"job_pool": "thread"}), job_id)
    message = (
        f"seeded {len(codes)} simulated subjects ({', '.join(codes)}) with labelled trials, "
        "2 devices, a queued BO tuning job"
        + (f" and a personalization run of {len(steps)} steps" if steps else "")
    )
    return DemoSeed(True, accounts, codes, message, accounts_file)
