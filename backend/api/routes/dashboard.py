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


@router.get("/")
def index() -> Response:
    return _file(ROOT, "index.html")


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
