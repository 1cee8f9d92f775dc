"""``/subjects/{id}/report.html`` and ``.pdf``: the per-subject clinical report (docs/report.md)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, Response

from ..db.engine import transaction
from ..deps import (  # the schemes and get_auth: the PDF route logs in in its own transaction
    CurrentUser,
    SessionDep,
    _session_cookie,
    _user_bearer,
    get_auth,
)
from ..report.build import Report, ReportCache, build_report
from ..report.pdf import find_chromium, html_to_pdf
from ..settings import Settings
from . import PathInt, Responses, documented

router = APIRouter(prefix="/subjects", tags=["reports"])

#: The document loads nothing: inline style and SVG only, no scripts, no other origin.
REPORT_CSP = (
    "default-src 'none'; style-src 'unsafe-inline'; img-src data:; base-uri 'none'; "
    "frame-ancestors 'none'"  # never inside another site's frame (clickjacking)
)
_404 = documented(status_404="No such subject.")


def _reports(request: Request) -> ReportCache:
    """This app's report cache (made on first use)."""
    state = request.app.state
    if not hasattr(state, "reports"):
        state.reports = ReportCache()
    cache: ReportCache = state.reports
    return cache


def _media(media_type: str, text: str) -> Responses:
    schema = {"type": "string"} | ({"format": "binary"} if "pdf" in media_type else {})
    return {200: {"description": text, "content": {media_type: {"schema": schema}}}}


@router.get(
    "/{subject_id}/report.html",
    response_class=HTMLResponse,
    responses=_media("text/html", "The report as one self-contained HTML document.") | _404,
)
def report_html(
    subject_id: PathInt, request: Request, session: SessionDep, _user: CurrentUser
) -> HTMLResponse:
    """Show the subject's report as printable, self-contained HTML."""
    report = build_report(session, subject_id=subject_id, cache=_reports(request))
    return HTMLResponse(report.html, headers={"Content-Security-Policy": REPORT_CSP})


def _report_to_print(
    request: Request, *, subject_id: int, bearer: str | None, cookie: str | None
) -> tuple[Report, str]:
    """Authenticate, find Chromium, build the report: one short transaction, closed on return."""
    settings: Settings = request.app.state.settings
    with transaction(request.app.state.sessions) as session:
        get_auth(request, session, bearer, cookie)
        chromium = find_chromium(settings.chromium_path)  # 503 before any report is built
        return build_report(session, subject_id=subject_id, cache=_reports(request)), chromium


@router.get(
    "/{subject_id}/report.pdf",
    response_class=Response,
    responses=_media("application/pdf", "The report printed to PDF (A4), as a download.")
    | _404
    | documented(
        status_503="Chromium is missing or failed, or another report is being printed "
        "(then Retry-After says when to try again): the message says what to do."
    ),
)
async def report_pdf(
    subject_id: PathInt,
    request: Request,
    bearer: Annotated[str | None, Depends(_user_bearer)],
    cookie: Annotated[str | None, Depends(_session_cookie)],
) -> Response:
    """Download the subject's report as PDF, printed by headless Chromium."""
    # No SessionDep: its session would stay open until the route returns, i.e. through the
    # print (up to a minute). The login and the report take a transaction of their own,
    # closed before Chromium starts.
    report, chromium = await run_in_threadpool(
        _report_to_print, request, subject_id=subject_id, bearer=bearer, cookie=cookie
    )
    pdf = await run_in_threadpool(
        html_to_pdf, report.html, chromium=chromium, key=report.content_key
    )
    disposition = f'attachment; filename="{report.filename_stem}.pdf"'
    return Response(pdf, media_type="application/pdf", headers={"Content-Disposition": disposition})
