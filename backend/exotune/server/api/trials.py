"""``/trials``: metadata, stop, samples, evaluation and the labels of one trial."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, BackgroundTasks, Query, Response, status

from ..db.engine import after_commit
from ..deps import CurrentUser, SessionDep, TwinHubDep
from ..schemas.labels import LabelCreate, LabelOut
from ..schemas.trials import SamplesOut, TrialOut
from ..serialization import jsonable
from ..services import evaluation, labels, live, samples, scoreboard, sessions, trial_rows, twin
from ..services.audit import actor_of
from . import MAX_PAGE, PageLimit, PageOffset, PathInt, documented
from .live import LiveHubDep

router = APIRouter(prefix="/trials", tags=["sessions and trials"])

_404 = documented(status_404="No such trial.")


@router.get("/{trial_id}", responses=_404)
def get_trial(trial_id: int, session: SessionDep, _user: CurrentUser) -> TrialOut:
    """Show a trial: status, sample counts, received and missing seqs, label count."""
    return TrialOut.model_validate(sessions.trial_summary(session, trial_id=trial_id))


@router.post("/{trial_id}/stop", responses=_404 | documented(status_409="The trial was imported."))
def stop_trial(
    trial_id: int,
    background: BackgroundTasks,
    session: SessionDep,
    user: CurrentUser,
    hub: TwinHubDep,
    live_hub: LiveHubDep,
) -> TrialOut:
    """Stop a recording trial (again: no change)."""
    sessions.stop_trial(session, trial_id=trial_id, actor=actor_of(user=user))
    after_commit(session, hub.notify, twin.device_of_trial(session, trial_id=trial_id))
    out = TrialOut.model_validate(sessions.trial_summary(session, trial_id=trial_id))
    background.add_task(live_hub.publish, trial_id, live.trial(out.model_dump(mode="json")))
    for target, notice in scoreboard.notices(session, trial_id=trial_id):
        background.add_task(live_hub.publish, target, notice)
    return out


@router.get("/{trial_id}/samples", responses=_404)
def get_samples(
    trial_id: int,
    session: SessionDep,
    _user: CurrentUser,
    max_points: Annotated[
        int | None, Query(ge=2, le=10_000_000, description="Decimate (stride) to at most this.")
    ] = None,
) -> SamplesOut:
    """Return the samples of a trial in seq order, optionally decimated."""
    trial = trial_rows.get_trial(session, trial_id=trial_id)
    document = samples.samples_document(session, trial=trial, max_points=max_points)
    return SamplesOut.model_validate(document)


@router.get(
    "/{trial_id}/evaluation",
    responses=_404
    | documented(
        status_409="No samples, no labels, or missing chunks.",
        status_422="No default thresholds for the subject's exoskeleton.",
    ),
)
def get_evaluation(
    trial_id: int,
    session: SessionDep,
    _user: CurrentUser,
    threshold_set_id: Annotated[
        int | None, Query(description="A threshold set of the subject; default: Table I.")
    ] = None,
    early_s: Annotated[
        float,
        Query(ge=0, le=5, description="A switch up to this long before the label counts."),
    ] = evaluation.DEFAULT_EARLY_S,
    late_strides: Annotated[
        float,
        Query(gt=0, le=5, description="A switch up to this many gait cycles after it counts."),
    ] = evaluation.DEFAULT_LATE_STRIDES,
) -> dict[str, Any]:
    """Evaluate a labelled trial: accuracy, false switches and time in a wrong mode."""
    report = evaluation.evaluate_trial(
        session,
        trial_id=trial_id,
        threshold_set_id=threshold_set_id,
        early_s=early_s,
        late_strides=late_strides,
    )
    return dict(jsonable(report))


@router.post(
    "/{trial_id}/labels",
    status_code=status.HTTP_201_CREATED,
    responses=_404
    | documented(
        status_200="A retry of a stored label (same client_id, same values).",
        status_409="The client_id is taken by a different label.",
    ),
)
def create_label(
    trial_id: PathInt,
    body: LabelCreate,
    response: Response,
    background: BackgroundTasks,
    session: SessionDep,
    user: CurrentUser,
    live_hub: LiveHubDep,
) -> LabelOut:
    """Label a mode change; idempotent by client_id."""
    label, created = labels.create_label(
        session, trial_id=trial_id, label_in=body, user_id=user.id, actor=actor_of(user=user)
    )
    out = LabelOut.model_validate(label)
    if created:
        message = live.label("created", out.model_dump(mode="json"))
        background.add_task(live_hub.publish, out.trial_id, message)  # after the commit
        for target, notice in scoreboard.notices(session, trial_id=out.trial_id):
            background.add_task(live_hub.publish, target, notice)
    else:
        response.status_code = status.HTTP_200_OK
    return out


@router.get("/{trial_id}/labels", responses=_404)
def list_labels(
    trial_id: int,
    session: SessionDep,
    _user: CurrentUser,
    include_deleted: Annotated[
        bool, Query(description="Also the deleted labels (with their deleted_at).")
    ] = False,
    limit: PageLimit = MAX_PAGE,
    offset: PageOffset = 0,
) -> list[LabelOut]:
    """List the trial's labels by corrected time (deleted ones only if asked for)."""
    found = labels.list_labels(
        session, trial_id=trial_id, include_deleted=include_deleted, limit=limit, offset=offset
    )
    return [LabelOut.model_validate(x) for x in found]
