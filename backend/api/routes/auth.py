"""POST /auth/token: OAuth2 password form → short-lived bearer JWT. Rate limited, audited."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Form, HTTPException, Request, status

from backend.api.deps import (
    CurrentUser,
    LoginLimiterDep,
    SessionDep,
    SettingsDep,
    audit,
    client_ip,
)
from backend.api.errors import error_responses
from backend.db import crud
from backend.schemas.common import clean_text
from backend.schemas.users import Token
from backend.security import create_access_token, verify_password

router = APIRouter(prefix="/auth", tags=["auth"])

FormText = Annotated[str, Form(min_length=1, max_length=128, pattern=r"^[^\x00]*$")]


@router.post(
    "/token",
    response_model=Token,
    responses=error_responses(401, 429),
    summary="Log in with username and password (OAuth2 password flow)",
)
def login(
    request: Request,
    db: SessionDep,
    settings: SettingsDep,
    limiter: LoginLimiterDep,
    username: Annotated[str, Form(min_length=1, max_length=64, pattern=r"^[^\x00]*$")],
    password: FormText,
    grant_type: Annotated[str | None, Form(pattern=r"^password$")] = None,
    scope: Annotated[str, Form(max_length=256, pattern=r"^[^\x00]*$")] = "",
) -> Token:
    try:
        clean_text(username)
        clean_text(password)
    except ValueError as exc:
        raise ValueError(f"username/password: {exc}") from exc
    keys = (f"user:{username.lower()}", f"ip:{client_ip(request)}")
    wait_s = max(limiter.retry_after_s(k) for k in keys)
    if wait_s > 0:
        audit(db, request, None, "login", "user", "", outcome="rate_limited", username=username)
        db.commit()
        raise HTTPException(
            status_code=status.HTTP_429_TOO_MANY_REQUESTS,
            detail=f"too many failed logins; retry in {int(wait_s) + 1} s",
            headers={"Retry-After": str(int(wait_s) + 1)},
        )
    user = crud.get_user_by_username(db, username=username)
    ok = verify_password(password, user.password_hash if user else None)
    if not ok or user is None or not user.is_active:
        for k in keys:
            limiter.record(k)
        audit(
            db,
            request,
            user,
            "login",
            "user",
            user.id if user else "",
            outcome="failure",
            username=username,
        )
        db.commit()
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="incorrect username or password",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return _issue_token(db, request, settings, user, "login")


@router.post(
    "/refresh",
    response_model=Token,
    responses=error_responses(401),
    summary="A fresh token for a valid one (a long session keeps its right to e-stop)",
)
def refresh(request: Request, db: SessionDep, settings: SettingsDep, user: CurrentUser) -> Token:
    return _issue_token(db, request, settings, user, "token_refresh")


def _issue_token(db: Any, request: Request, settings: Any, user: Any, action: str) -> Token:
    """A bearer token for ``user``, audited as ``action`` (login or refresh)."""
    token, expires_in_s = create_access_token(
        user_id=user.id,
        role=user.role,
        secret=settings.secret,
        expire_minutes=settings.access_token_expire_minutes,
        algorithm=settings.jwt_algorithm,
    )
    audit(db, request, user, action, "user", user.id)
    return Token(access_token=token, token_type="bearer", expires_in=expires_in_s)
