"""Global exception handlers: every error is a 4xx with a message; nothing leaks a traceback."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, IntegrityError, OperationalError
from sqlalchemy.orm.exc import StaleDataError

from backend.db.crud import ConflictError, PreconditionFailed
from backend.schemas.common import ErrorOut
from therapy.catalogue import PlanRefusedError

log = logging.getLogger("backend.api")

_DESCRIPTIONS: dict[int, str] = {
    401: "not authenticated (missing, invalid or expired bearer token)",
    403: "this role may not do this",
    404: "not found, or not visible to this user",
    409: "conflicts with the record's state (e.g. an illegal status transition)",
    412: "If-Match names a version that is no longer current",
    413: "request body too large",
    429: "too many attempts; see Retry-After",
    503: "temporarily unavailable (e.g. the audit log could not be written); see Retry-After",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the given error codes (body: ``{"detail": str}``)."""
    return {code: {"model": ErrorOut, "description": _DESCRIPTIONS[code]} for code in codes}


def validation_error(message: str, loc: list[str | int] | None = None) -> JSONResponse:
    """A 422 in the same shape as FastAPI's request validation errors."""
    return JSONResponse(
        status_code=422,
        content={"detail": [{"loc": loc or ["body"], "msg": message[:500], "type": "value_error"}]},
    )


def _message(exc: Exception) -> str:
    text = str(exc) or exc.__class__.__name__
    return text[:500]


def _clean_errors(errors: Any) -> list[dict[str, Any]]:
    """Validation errors without the offending input (may be huge, binary or sensitive)."""
    out: list[dict[str, Any]] = []
    for err in list(errors)[:50]:
        loc = [p if isinstance(p, int | str) else str(p) for p in err.get("loc", ())]
        msg = str(err.get("msg", "invalid"))
        loc = [p[:100] if isinstance(p, str) else p for p in loc]
        out.append({"loc": loc, "msg": msg[:500], "type": str(err.get("type", "value_error"))})
    return out


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _clean_errors(exc.errors())})

    @app.exception_handler(PreconditionFailed)
    async def _precondition(_: Request, exc: PreconditionFailed) -> JSONResponse:
        return JSONResponse(status_code=412, content={"detail": _message(exc)})

    @app.exception_handler(ConflictError)
    async def _conflict(_: Request, exc: ConflictError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": _message(exc)})

    @app.exception_handler(StaleDataError)
    async def _stale(_: Request, exc: StaleDataError) -> JSONResponse:
        return JSONResponse(
            status_code=412,
            content={"detail": "the record changed while you edited it; re-read and retry"},
        )

    @app.exception_handler(IntegrityError)
    async def _integrity(_: Request, exc: IntegrityError) -> JSONResponse:
        log.info("integrity error: %s", exc.orig)
        return JSONResponse(
            status_code=409,
            content={"detail": "conflicts with an existing record (duplicate or still referenced)"},
        )

    @app.exception_handler(DataError)
    async def _data(_: Request, exc: DataError) -> JSONResponse:
        return validation_error("value out of range for storage")

    @app.exception_handler(PlanRefusedError)
    async def _refused(_: Request, exc: PlanRefusedError) -> JSONResponse:
        # the plain message where a form shows it, with the plan change that runs and the
        # engineering detail (the dashboard's "details" toggle)
        a = exc.advice
        item = {"loc": ["body"], "msg": a.message[:500], "type": "plan_refused"}
        return JSONResponse(
            status_code=422,
            content={"detail": [item | {"suggestion": a.suggestion, "details": a.details[:2000]}]},
        )

    @app.exception_handler(ValueError)
    async def _value(_: Request, exc: ValueError) -> JSONResponse:
        return validation_error(_message(exc))

    @app.exception_handler(LookupError)
    async def _lookup(_: Request, exc: LookupError) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": _message(exc).strip("'\"")})

    @app.exception_handler(PermissionError)
    async def _perm(_: Request, exc: PermissionError) -> JSONResponse:
        return JSONResponse(status_code=403, content={"detail": _message(exc)})

    @app.exception_handler(OperationalError)
    async def _operational(_: Request, exc: OperationalError) -> JSONResponse:
        log.warning("database unavailable: %s", exc.orig)
        return JSONResponse(
            status_code=503,
            content={"detail": "database busy or unavailable; retry"},
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(TimeoutError)
    async def _timeout(_: Request, exc: TimeoutError) -> JSONResponse:
        log.warning("timed out: %s", exc)
        return JSONResponse(
            status_code=503,
            content={"detail": f"busy, retry: {_message(exc)}"},
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error")
        return JSONResponse(status_code=500, content={"detail": "internal error (logged)"})
