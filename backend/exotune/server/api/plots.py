"""``/plots``: plotly figures (``{"data": [...], "layout": {...}}``) for ``Plotly.newPlot``."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel

from ..deps import CurrentUser, SessionDep
from ..services.plots import jobs as job_plots
from ..services.plots import overlay as overlay_plots
from ..services.plots import subjects as subject_plots
from ..services.plots import surfaces as surface_plots
from ..services.plots import trials as trial_plots
from . import documented

router = APIRouter(prefix="/plots", tags=["plots"])

_TRIAL = documented(
    status_404="No such trial, or no such threshold set of its subject.",
    status_409="The trial has no samples yet.",
    status_422=(
        "An empty or inverted window, no Table I defaults for the exoskeleton, or both "
        "threshold_set_id and table_i (or both compare_threshold_set_id and compare_table_i)."
    ),
)
_SUBJECT = documented(status_404="No such subject, or no such threshold set of it.")
_JOB = documented(status_404="No such tuning job.")
SetId = Annotated[
    int | None,
    Query(description="A threshold set of the subject; default: approved, else Table I."),
]


class Figure(BaseModel):
    """A plotly figure: traces and layout, as ``Plotly.newPlot(div, data, layout)`` takes them."""

    data: list[dict[str, Any]]
    layout: dict[str, Any]


@router.get("/trials/{trial_id}/timeline", responses=_TRIAL)
def trial_timeline(
    trial_id: int,
    session: SessionDep,
    _user: CurrentUser,
    threshold_set_id: SetId = None,
    t0: Annotated[
        float | None, Query(description="Window start (s from the trial's start).")
    ] = None,
    t1: Annotated[float | None, Query(description="Window end (s from the trial's start).")] = None,
    max_points: Annotated[
        int, Query(ge=2, le=1_000_000, description="Decimate (stride) each signal to at most this.")
    ] = trial_plots.DEFAULT_MAX_POINTS,
    table_i: Annotated[
        bool,
        Query(
            description="Replay with the Table I defaults even if the subject has an approved set."
        ),
    ] = False,
    compare_threshold_set_id: Annotated[
        int | None,
        Query(description="A second set of the subject: its decisions and explanations too."),
    ] = None,
    compare_table_i: Annotated[
        bool, Query(description="Compare with the Table I defaults.")
    ] = False,
) -> Figure:
    """Plot θ, θ̇, GRF, gait events, GT vs FSM modes, transitions and the FSM's decisions."""
    figure = trial_plots.trial_timeline(
        session,
        trial_id=trial_id,
        threshold_set_id=threshold_set_id,
        t0_s=t0,
        t1_s=t1,
        max_points=max_points,
        table_i=table_i,
        compare_threshold_set_id=compare_threshold_set_id,
        compare_table_i=compare_table_i,
    )
    return Figure.model_validate(figure)


@router.get(
    "/subjects/{subject_id}/icf",
    responses=_SUBJECT | documented(status_409="The subject has no labelled trials."),
)
def subject_icf(
    subject_id: int,
    session: SessionDep,
    _user: CurrentUser,
    threshold_set_id: SetId = None,
    compare_threshold_set_id: Annotated[
        int | None, Query(description="A second set of the subject, drawn as 'new'.")
    ] = None,
) -> Figure:
    """Plot the ICF values of the subject's transition cycles and steady events, with thresholds."""
    figure = subject_plots.subject_icf(
        session,
        subject_id=subject_id,
        threshold_set_id=threshold_set_id,
        compare_threshold_set_id=compare_threshold_set_id,
    )
    return Figure.model_validate(figure)


@router.get(
    "/subjects/{subject_id}/overlay",
    responses=_SUBJECT
    | documented(
        status_409="No labelled instance of the transition in the chosen trials.",
        status_422=(
            "An unknown transition, a window outside 0.5–10 s, or a trial of another subject."
        ),
    ),
)
def subject_overlay(
    subject_id: int,
    session: SessionDep,
    _user: CurrentUser,
    transition: Annotated[str, Query(description="W-S, S-W, W-SA, SA-W, W-SD or SD-W.")],
    window_s: Annotated[
        float,
        Query(
            ge=overlay_plots.MIN_WINDOW_S,
            le=overlay_plots.MAX_WINDOW_S,
            description="Seconds drawn either side of each label.",
        ),
    ] = overlay_plots.DEFAULT_WINDOW_S,
    trial_ids: Annotated[
        str | None,
        Query(description="Trials of the subject, e.g. 1,2,3; default: every labelled one."),
    ] = None,
    threshold_set_id: SetId = None,
    compare_threshold_set_id: Annotated[
        int | None, Query(description="A second set of the subject, drawn dashed.")
    ] = None,
) -> Figure:
    """Overlay the subject's trials at each labelled instance of one transition."""
    figure = overlay_plots.subject_overlay(
        session,
        subject_id=subject_id,
        transition=transition,
        window_s=window_s,
        trial_ids=trial_ids,
        threshold_set_id=threshold_set_id,
        compare_threshold_set_id=compare_threshold_set_id,
    )
    return Figure.model_validate(figure)


@router.get(
    "/subjects/{subject_id}/threshold-history",
    responses=documented(status_404="No such subject."),
)
def threshold_history(subject_id: int, session: SessionDep, _user: CurrentUser) -> Figure:
    """Plot each threshold over the subject's threshold-set versions, marked by status."""
    return Figure.model_validate(subject_plots.threshold_history(session, subject_id=subject_id))


@router.get(
    "/tuning-jobs/{job_id}/accuracy",
    responses=_JOB | documented(status_409="The job has no result (yet)."),
)
def job_accuracy(job_id: int, session: SessionDep, _user: CurrentUser) -> Figure:
    """Plot the accuracy per transition before and after the job, on its evaluation trials."""
    return Figure.model_validate(job_plots.job_accuracy(session, job_id=job_id))


@router.get(
    "/tuning-jobs/{job_id}/surrogate",
    responses=_JOB | documented(status_409="An SBA job, or a BO job without evaluations yet."),
)
def job_surrogate(job_id: int, session: SessionDep, _user: CurrentUser) -> Figure:
    """Plot BO's surrogate mean and acquisition with its samples beside GSA's J grid."""
    return Figure.model_validate(surface_plots.job_surrogate(session, job_id=job_id))


@router.get(
    "/tuning-jobs/{job_id}/convergence",
    responses=_JOB | documented(status_409="An SBA job (no objective evaluations)."),
)
def job_convergence(job_id: int, session: SessionDep, _user: CurrentUser) -> Figure:
    """Plot J per evaluation and the best so far (also while the job runs)."""
    return Figure.model_validate(job_plots.job_convergence(session, job_id=job_id))
