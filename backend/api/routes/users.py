"""/users (admin manages users; everyone reads /users/me) and /audit (admin)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request, status
from pydantic import BaseModel, ConfigDict

from backend.api.deps import Admin, CurrentUser, SessionDep, audit
from backend.api.errors import error_responses
from backend.db import crud
from backend.db.models import User
from backend.schemas.common import INT32_MAX, Page
from backend.schemas.users import UserCreate, UserOut, UserUpdate

router = APIRouter(tags=["users"], responses=error_responses(401, 403))

UserIdPath = Annotated[int, Path(ge=1, le=INT32_MAX)]


class AuditOut(BaseModel):
    id: int
    at: datetime
    user_id: int | None
    username: str
    role: str
    action: str
    resource_type: str
    resource_id: str
    outcome: str
    ip: str
    detail: dict[str, Any]

    model_config = ConfigDict(from_attributes=True)


@router.get("/users/me", response_model=UserOut, responses=error_responses(401))
def read_me(user: CurrentUser) -> UserOut:
    return UserOut.model_validate(user)


@router.get("/users", response_model=Page[UserOut])
def list_users(
    request: Request,
    db: SessionDep,
    admin: Admin,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=INT32_MAX)] = 0,
) -> Page[UserOut]:
    rows, total = crud.list_users(db, limit=limit, offset=offset)
    audit(db, request, admin, "list", "user", "")
    return Page[UserOut](
        items=[UserOut.model_validate(u) for u in rows], total=total, limit=limit, offset=offset
    )


@router.post(
    "/users",
    status_code=status.HTTP_201_CREATED,
    response_model=UserOut,
    responses=error_responses(401, 403, 409),
)
def create_user(body: UserCreate, request: Request, db: SessionDep, admin: Admin) -> UserOut:
    user = crud.create_user(
        db,
        username=body.username,
        password=body.password,
        role=body.role,
        full_name=body.full_name,
    )
    audit(db, request, admin, "create", "user", user.id, detail={"role": user.role})
    return UserOut.model_validate(user)


def _user_or_404(db: SessionDep, user_id: int) -> User:
    user = db.get(User, user_id)
    if user is None:
        raise LookupError(f"user {user_id} not found")
    return user


@router.get("/users/{user_id}", response_model=UserOut, responses=error_responses(401, 403, 404))
def read_user(user_id: UserIdPath, request: Request, db: SessionDep, admin: Admin) -> UserOut:
    user = _user_or_404(db, user_id)
    audit(db, request, admin, "read", "user", user.id)
    return UserOut.model_validate(user)


@router.patch("/users/{user_id}", response_model=UserOut, responses=error_responses(401, 403, 404))
def update_user(
    user_id: UserIdPath, body: UserUpdate, request: Request, db: SessionDep, admin: Admin
) -> UserOut:
    user = _user_or_404(db, user_id)
    changes = {k: v for k, v in body.model_dump(exclude_unset=True).items() if v is not None}
    if user.id == admin.id and (
        changes.get("role", "admin") != "admin" or changes.get("is_active") is False
    ):
        raise ValueError("role/is_active: an admin cannot demote or deactivate themselves")
    crud.update_user(db, user=user, changes=changes)
    fields = sorted(changes)
    audit(db, request, admin, "update", "user", user.id, detail={"fields": fields})
    return UserOut.model_validate(user)


@router.get("/audit", response_model=Page[AuditOut], tags=["audit"])
def list_audit(
    request: Request,
    db: SessionDep,
    admin: Admin,
    action: Annotated[str | None, Query(max_length=48, pattern=r"^[a-z_. ]+$")] = None,
    user_id: Annotated[int | None, Query(ge=1, le=INT32_MAX)] = None,
    resource_type: Annotated[str | None, Query(max_length=32, pattern=r"^[a-z_]+$")] = None,
    resource_id: Annotated[
        str | None, Query(max_length=64, pattern=r"^[A-Za-z0-9_ /{}-]*$")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
    offset: Annotated[int, Query(ge=0, le=INT32_MAX)] = 0,
) -> Page[AuditOut]:
    rows, total = crud.list_audit(
        db,
        action=action,
        user_id=user_id,
        resource_type=resource_type,
        resource_id=resource_id,
        limit=limit,
        offset=offset,
    )
    return Page[AuditOut](
        items=[AuditOut.model_validate(r) for r in rows], total=total, limit=limit, offset=offset
    )
