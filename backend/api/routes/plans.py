"""/plans: therapy prescriptions (mode, trajectory, parameters, length, progression)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response, status

from backend.api.deps import (
    Clinician,
    CurrentUser,
    PlanIdPath,
    SessionDep,
    audit,
    get_patient_for_user,
    get_plan_for_user,
)
from backend.api.errors import error_responses
from backend.api.routes.patients import IfMatch, parse_if_match
from backend.db import crud
from backend.schemas.common import INT32_MAX, Page
from backend.schemas.plans import PlanCreate, PlanOut, PlanUpdate
from backend.services import sessions

router = APIRouter(prefix="/plans", tags=["plans"], responses=error_responses(401, 403))

PlanSort = Literal[
    "id", "-id", "name", "-name", "created_at", "-created_at", "updated_at", "-updated_at"
]


@router.get("", response_model=Page[PlanOut], responses=error_responses(401))
def list_plans(
    request: Request,
    db: SessionDep,
    user: CurrentUser,
    patient_id: Annotated[int | None, Query(ge=1, le=INT32_MAX)] = None,
    q: Annotated[str | None, Query(max_length=100, pattern=r"^[^\x00]*$")] = None,
    active: bool | None = None,
    sort: PlanSort = "-created_at",
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=INT32_MAX)] = 0,
) -> Page[PlanOut]:
    rows, total = crud.search_plans(
        db,
        user=user,
        patient_id=patient_id,
        q=q,
        active=active,
        sort=(sort,),
        limit=limit,
        offset=offset,
    )
    audit(db, request, user, "list", "plan", "", detail={"count": len(rows)})
    return Page[PlanOut](
        items=[PlanOut.model_validate(p) for p in rows], total=total, limit=limit, offset=offset
    )


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=PlanOut,
    responses=error_responses(401, 403, 404),
)
def create_plan(body: PlanCreate, request: Request, db: SessionDep, user: Clinician) -> PlanOut:
    patient = get_patient_for_user(db, user, body.patient_id, request)
    sessions.check_device(body.device)
    body.parameters = sessions.with_gait_defaults(
        body.device, body.mode, body.trajectory, body.parameters
    )
    sessions.validate_plan(
        patient, device=body.device, mode=body.mode, trajectory=body.trajectory,
        parameters=body.parameters, duration_s=body.duration_s,
    )  # fmt: skip
    plan = crud.create_plan(db, user=user, data=body.model_dump())
    audit(db, request, user, "create", "plan", plan.id, detail={"patient_id": plan.patient_id})
    return PlanOut.model_validate(plan)


@router.get("/{plan_id}", response_model=PlanOut, responses=error_responses(401, 404))
def read_plan(plan_id: PlanIdPath, request: Request, db: SessionDep, user: CurrentUser) -> PlanOut:
    plan = get_plan_for_user(db, user, plan_id, request)
    audit(db, request, user, "read", "plan", plan.id)
    return PlanOut.model_validate(plan)


@router.patch(
    "/{plan_id}", response_model=PlanOut, responses=error_responses(401, 403, 404, 409, 412)
)
def update_plan(
    plan_id: PlanIdPath,
    body: PlanUpdate,
    request: Request,
    db: SessionDep,
    user: Clinician,
    if_match: IfMatch = None,
) -> PlanOut:
    plan = get_plan_for_user(db, user, plan_id, request)
    changes = {k: v for k, v in body.model_dump(exclude_unset=True).items() if v is not None}
    if "device" in changes:
        sessions.check_device(changes["device"])
    if changes.keys() & {"device", "mode", "trajectory", "parameters", "duration_s"}:
        sessions.validate_plan(
            get_patient_for_user(db, user, plan.patient_id, request),
            device=changes.get("device", plan.device),
            mode=changes.get("mode", plan.mode),
            trajectory=changes.get("trajectory", plan.trajectory),
            parameters=changes.get("parameters", plan.parameters),
            duration_s=changes.get("duration_s", plan.duration_s),
        )
    plan = crud.update_plan(db, plan=plan, changes=changes, if_match=parse_if_match(if_match))
    audit(db, request, user, "update", "plan", plan.id, detail={"fields": sorted(changes)})
    return PlanOut.model_validate(plan)


@router.delete(
    "/{plan_id}", status_code=status.HTTP_204_NO_CONTENT, responses=error_responses(401, 403, 404)
)
def delete_plan(plan_id: PlanIdPath, request: Request, db: SessionDep, user: Clinician) -> Response:
    plan = get_plan_for_user(db, user, plan_id, request)
    crud.delete_plan(db, plan=plan)
    audit(db, request, user, "delete", "plan", plan_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
