"""The clinician dashboard: static files from ``frontend_static/`` at ``/``, and the npm
libraries it uses from ``frontend_static/node_modules`` at ``/vendor/`` (no build step)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, RedirectResponse, Response

ROOT = Path(__file__).resolve().parents[3] / "frontend_static"
VENDOR = ROOT / "node_modules"
#: Only these npm packages' files are served (never the whole node_modules tree).
VENDOR_PACKAGES = ("uplot",)
_TYPES = {
    ".js": "text/javascript",
    ".css": "text/css",
    ".html": "text/html",
    ".svg": "image/svg+xml",
}

router = APIRouter(include_in_schema=False)


def _file(base: Path, rel: str) -> Response:
    if "\x00" in rel or len(rel) > 300:
        raise HTTPException(404, "not found")
    path = (base / rel).resolve()
    if not path.is_relative_to(base.resolve()) or not path.is_file():
        raise HTTPException(404, "not found")
    media = _TYPES.get(path.suffix, "application/octet-stream")
    headers = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
    return FileResponse(path, media_type=media, headers=headers)


STYLESHEET_LINK = '<link rel="stylesheet" href="/static/styles.css" />'
_inlined: dict[str, tuple[tuple[float, float], bytes]] = {}


def inlined_index() -> bytes:
    """``index.html`` with ``styles.css`` inlined: the first paint waits for one request, not
    two (measured on a busy host: the stylesheet arrived ~175 ms after the HTML). Rebuilt when
    either file changes."""
    html_path, css_path = ROOT / "index.html", ROOT / "styles.css"
    key = (html_path.stat().st_mtime, css_path.stat().st_mtime)
    cached = _inlined.get("index")
    if cached is not None and cached[0] == key:
        return cached[1]
    html = html_path.read_text(encoding="utf-8")
    css = css_path.read_text(encoding="utf-8")
    if STYLESHEET_LINK in html and "</style" not in css:
        html = html.replace(STYLESHEET_LINK, f"<style>\n{css}</style>", 1)
    body = html.encode("utf-8")
    _inlined["index"] = (key, body)
    return body


@router.get("/")
def index() -> Response:
    headers = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}
    return Response(inlined_index(), media_type="text/html; charset=utf-8", headers=headers)


@router.get("/dashboard")
def dashboard_alias() -> Response:
    return RedirectResponse("/", status_code=307)


@router.get("/static/{path:path}")
def static(path: str) -> Response:
    if path.startswith("node_modules") or path.startswith("package"):
        raise HTTPException(404, "not found")
    return _file(ROOT, path)


@router.get("/vendor/{package}/{path:path}")
def vendor(package: str, path: str) -> Response:
    if package not in VENDOR_PACKAGES:
        raise HTTPException(404, "not found")
    if not (VENDOR / package).is_dir():
        raise HTTPException(
            503, f"dashboard library {package!r} missing: run `npm install` in frontend_static/"
        )
    return _file(VENDOR / package, path)
