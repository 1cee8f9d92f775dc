"""The dashboard: static pages from ``frontend/`` (shipped as ``exotune.frontend``) and plotly.js.

Served with a Content-Security-Policy that allows nothing from outside the server and no
inline script, so a clinic without internet works and an injected string cannot run. The
entry points carry ``?v=<hash of the frontend files>`` so a new release is fetched at once;
every file is served with ``Cache-Control: no-cache`` (revalidated by ETag, so a cheap 304).
"""

from __future__ import annotations

import hashlib
from importlib.resources import files
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, HTMLResponse, Response
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

FRONTEND_DIR = Path(str(files("exotune.frontend")))
PLOTLY_JS = Path(str(files("plotly") / "package_data" / "plotly.min.js"))
ASSET_VERSION_MARK = "__ASSET_VERSION__"

# plotly.js sets style attributes and fills <style> rules from script: 'unsafe-inline'
# for styles only; scripts stay 'self' (no inline script, no eval, no outside origin).
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-cache",
}


def _is_asset(path: Path) -> bool:
    """True for the dashboard's own files, not the package's ``__init__.py`` and its bytecode."""
    return path.suffix not in {".py", ".pyc"}


def asset_version(root: Path = FRONTEND_DIR) -> str:
    """A short hash of every frontend file's path and bytes (the package marker aside)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and _is_asset(p)):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


class _WithHeaders:
    """Add the dashboard's security and caching headers to every response of ``app``."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                for name, value in SECURITY_HEADERS.items():
                    if name.lower().encode() not in present:
                        headers.append((name.lower().encode(), value.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def mount_frontend(app: FastAPI) -> None:
    """Serve the dashboard at ``/`` and its files under ``/static``."""
    version = asset_version()
    index_html = (
        (FRONTEND_DIR / "index.html").read_text("utf-8").replace(ASSET_VERSION_MARK, version)
    )

    @app.get("/", include_in_schema=False)
    def dashboard() -> HTMLResponse:
        """Open the dashboard (a single page; its views are addressed by #/…)."""
        return HTMLResponse(index_html, headers=SECURITY_HEADERS)

    @app.get("/static/vendor/plotly.min.js", include_in_schema=False)
    def plotly_js() -> Response:
        """plotly.js from the installed plotly package (no CDN: clinics may be offline)."""
        return FileResponse(PLOTLY_JS, media_type="text/javascript", headers=SECURITY_HEADERS)

    app.mount("/static", _WithHeaders(StaticFiles(directory=FRONTEND_DIR)), name="static")
