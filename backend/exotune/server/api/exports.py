"""Trial files (exotune CSV, Parquet) and the cohort CSV, as downloads (docs/export.md).

Who may: any logged-in user, as for the samples, evaluations, subjects and threshold
sets these files are made of (all pseudonymous: subject codes, never names).
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from ..deps import CurrentUser, SessionDep
from ..services import trial_export
from . import PathInt, Responses, documented

router = APIRouter(tags=["exports"])

CSV = "text/csv"
PARQUET = "application/vnd.apache.parquet"
_TRIAL_ERRORS = documented(
    status_404="No such trial.", status_409="The trial has no samples yet, or misses chunks."
)


def _media(media_type: str, text: str, *, binary: bool = False) -> Responses:
    schema = {"type": "string"} | ({"format": "binary"} if binary else {})
    return {200: {"description": text, "content": {media_type: {"schema": schema}}}}


def _download(file: trial_export.TrialFile, media_type: str) -> Response:
    disposition = f'attachment; filename="{file.filename}"'
    return Response(
        file.content, media_type=media_type, headers={"Content-Disposition": disposition}
    )


@router.get(
    "/trials/{trial_id}/export.csv",
    response_class=Response,
    responses=_media(CSV, "The trial as an exotune trial CSV file (docs/trial-format.md).")
    | _TRIAL_ERRORS,
)
def export_trial_csv(trial_id: PathInt, session: SessionDep, _user: CurrentUser) -> Response:
    """Download a trial as an exotune trial CSV: samples, ground-truth and device modes."""
    file = trial_export.export_trial(session, trial_id=trial_id, file_format="csv")
    return _download(file, f"{CSV}; charset=utf-8")


@router.get(
    "/trials/{trial_id}/export.parquet",
    response_class=Response,
    responses=_media(PARQUET, "The trial as a Parquet file (docs/export.md).", binary=True)
    | _TRIAL_ERRORS,
)
def export_trial_parquet(trial_id: PathInt, session: SessionDep, _user: CurrentUser) -> Response:
    """Download a trial as Parquet: typed columns, metadata as key-value metadata."""
    file = trial_export.export_trial(session, trial_id=trial_id, file_format="parquet")
    return _download(file, PARQUET)


@router.get(
    "/cohort.csv",
    response_class=Response,
    responses=_media(CSV, "One row per subject and transition (columns in docs/export.md).")
    | documented(status_422="A subject's trials or threshold set cannot be evaluated."),
)
def export_cohort_csv(session: SessionDep, _user: CurrentUser) -> Response:
    """Download the cohort: per subject and transition, counts, thresholds and accuracies."""
    text = trial_export.cohort_csv(session)
    disposition = 'attachment; filename="exotune-cohort.csv"'
    return Response(
        text.encode("utf-8"),
        media_type=f"{CSV}; charset=utf-8",
        headers={"Content-Disposition": disposition},
    )
