"""Queries and writes on the records. Keyword-only arguments; no HTTP in here.

Errors: ``LookupError`` (not found / not visible), ``PermissionError`` (role may not),
``ConflictError`` (state or version conflict), ``ValueError`` (bad value, names the field).
The API maps them to 404 / 403 / 409 / 422.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from datetime import date, datetime
from typing import Any, Protocol

from sqlalchemy import Row, Select, String, cast, func, or_, select, update
from sqlalchemy.orm import Session

from backend.db import data_version  # noqa: F401  (registers data_versions on Base.metadata)
from backend.db.base import utcnow
from backend.db.models import (
    TERMINAL_STATUSES,
    AuditLog,
    Patient,
    Report,
    SessionEvent,
    TherapyPlan,
    TherapySession,
    User,
    care_team,
)
from backend.security import hash_password


class ConflictError(Exception):
    """The request conflicts with the record's current state or version."""


class PreconditionFailed(ConflictError):
    """``If-Match`` names a version that is no longer current."""


# ---------------------------------------------------------------- audit


def add_audit(
    db: Session,
    *,
    action: str,
    user: User | None = None,
    username: str = "",
    resource_type: str = "",
    resource_id: int | str = "",
    outcome: str = "success",
    ip: str = "",
    detail: Mapping[str, Any] | None = None,
) -> AuditLog:
    """Append one audit row (committed with the caller's transaction)."""
    row = AuditLog(
        user_id=user.id if user else None,
        username=(user.username if user else username)[:64],
        role=user.role if user else "",
        action=action[:48],
        resource_type=resource_type[:32],
        resource_id=str(resource_id)[:64],
        outcome=outcome[:16],
        ip=ip[:64],
        detail=dict(detail or {}),
    )
    db.add(row)
    return row


def list_audit(
    db: Session,
    *,
    action: str | None = None,
    user_id: int | None = None,
    resource_type: str | None = None,
    resource_id: str | None = None,
    limit: int = 100,
    offset: int = 0,
) -> tuple[list[AuditLog], int]:
    stmt = select(AuditLog)
    if action:
        stmt = stmt.where(AuditLog.action == action)
    if user_id is not None:
        stmt = stmt.where(AuditLog.user_id == user_id)
    if resource_type:
        stmt = stmt.where(AuditLog.resource_type == resource_type)
    if resource_id:
        stmt = stmt.where(AuditLog.resource_id == resource_id)
    total = db.scalar(select(func.count()).select_from(stmt.subquery())) or 0
    rows = db.scalars(stmt.order_by(AuditLog.id.desc()).limit(limit).offset(offset)).all()
    return list(rows), int(total)


# ---------------------------------------------------------------- users


def get_user_by_username(db: Session, *, username: str) -> User | None:
    return db.scalar(select(User).where(User.username == username))


def create_user(
    db: Session, *, username: str, password: str, role: str, full_name: str = ""
) -> User:
    if get_user_by_username(db, username=username) is not None:
        raise ConflictError(f"username {username!r} is taken")
    user = User(
        username=username, password_hash=hash_password(password), role=role, full_name=full_name
    )
    db.add(user)
    db.flush()
    return user


def update_user(db: Session, *, user: User, changes: Mapping[str, Any]) -> User:
    for key, value in changes.items():
        if key == "password":
            user.password_hash = hash_password(value)
        else:
            setattr(user, key, value)
    db.flush()
    return user


def list_users(db: Session, *, limit: int, offset: int) -> tuple[list[User], int]:
    total = db.scalar(select(func.count(User.id))) or 0
    rows = db.scalars(select(User).order_by(User.id).limit(limit).offset(offset)).all()
    return list(rows), int(total)


# ---------------------------------------------------------------- patients

PATIENT_SORT_FIELDS: dict[str, Any] = {
    "id": Patient.id,
    "mrn": Patient.mrn,
    "last_name": Patient.last_name,
    "first_name": Patient.first_name,
    "birth_date": Patient.birth_date,
    "created_at": Patient.created_at,
    "updated_at": Patient.updated_at,
}
#: Fields a researcher may sort on (sorting by a hidden field would leak it).
DEIDENTIFIED_SORT_FIELDS: frozenset[str] = frozenset({"id", "created_at", "updated_at"})


class UserLike(Protocol):
    """What the access rules read of a user: an ORM ``User`` or an API ``Principal``."""

    @property
    def id(self) -> int: ...
    @property
    def role(self) -> str: ...


def visible_patients(user: UserLike) -> Select[Any]:
    """Patients ``user`` may see: the care team's for a therapist, all for admin/researcher."""
    stmt = select(Patient)
    if user.role == "therapist":
        stmt = stmt.where(
            Patient.id.in_(select(care_team.c.patient_id).where(care_team.c.user_id == user.id))
        )
    return stmt


def get_patient(db: Session, *, user: User, patient_id: int) -> Patient:
    patient = db.scalar(visible_patients(user).where(Patient.id == patient_id))
    if patient is None:
        raise LookupError(f"patient {patient_id} not found")
    return patient


def _order(stmt: Select[Any], sort: Sequence[str], fields: Mapping[str, Any]) -> Select[Any]:
    order = []
    for key in sort:
        desc = key.startswith("-")
        col = fields[key.lstrip("-")]
        order.append(col.desc() if desc else col.asc())
    order.append(next(iter(fields.values())).asc())  # a stable tiebreak (the id)
    return stmt.order_by(*order)


def _page(
    db: Session,
    stmt: Select[Any],
    sort: Sequence[str],
    fields: Mapping[str, Any],
    limit: int,
    offset: int,
) -> tuple[list[Any], int]:
    """One page and the total; the COUNT query only when the page does not tell the total."""
    rows = list(db.scalars(_order(stmt, sort, fields).limit(limit).offset(offset)).all())
    if len(rows) < limit and (rows or offset == 0):
        return rows, offset + len(rows)
    total = db.scalar(select(func.count()).select_from(stmt.subquery())) or 0
    return rows, int(total)


def _patient_search(
    user: UserLike,
    q: str | None,
    sex: str | None,
    affected_side: str | None,
) -> Select[Any]:
    stmt = visible_patients(user)
    if q:
        like = f"%{q.lower()}%"
        if user.role == "researcher":  # only non-identifying fields are searchable
            stmt = stmt.where(func.lower(Patient.diagnosis).like(like))
        else:
            stmt = stmt.where(
                or_(
                    func.lower(Patient.last_name).like(like),
                    func.lower(Patient.first_name).like(like),
                    func.lower(Patient.mrn).like(like),
                    func.lower(Patient.diagnosis).like(like),
                )
            )
    if sex:
        stmt = stmt.where(Patient.sex == sex)
    if affected_side:
        stmt = stmt.where(Patient.affected_side == affected_side)
    return stmt


def search_patients(
    db: Session,
    *,
    user: UserLike,
    q: str | None = None,
    sex: str | None = None,
    affected_side: str | None = None,
    sort: Sequence[str] = ("last_name",),
    limit: int = 50,
    offset: int = 0,
) -> tuple[list[Patient], int]:
    stmt = _patient_search(user, q, sex, affected_side)
    return _page(db, stmt, sort, PATIENT_SORT_FIELDS, limit, offset)


def search_patient_rows(
    db: Session,
    *,
    user: UserLike,
    q: str | None = None,
    sex: str | None = None,
    affected_side: str | None = None,
    sort: Sequence[str] = ("last_name",),
    limit: int = 50,
    offset: int = 0,
    with_care_team: bool = True,
) -> tuple[list[Row[Any]], int]:
    """:func:`search_patients` as plain rows for list responses: no ORM objects.

    Rows have the patients table's columns (attribute access like the ORM object) and, with
    ``with_care_team``, ``care_team_ids``: the sorted user ids, aggregated in the same
    statement. One statement for the page (``limit + 1`` rows: a page that is not full tells
    the total), a COUNT only when there are more rows than the page holds."""
    stmt = _patient_search(user, q, sex, affected_side)
    columns: list[Any] = list(Patient.__table__.c)
    if with_care_team:
        columns.append(_care_team_column(db).label("care_team_csv"))
    rows_stmt = _order(stmt.with_only_columns(*columns), sort, PATIENT_SORT_FIELDS)
    rows = list(db.execute(rows_stmt.limit(limit + 1).offset(offset)).all())
    if len(rows) <= limit and (rows or offset == 0):
        return rows, offset + len(rows)
    total = db.scalar(select(func.count()).select_from(stmt.subquery())) or 0
    return rows[:limit], int(total)


def _care_team_column(db: Session) -> Any:
    """The patient's care-team user ids as one comma-separated string (a correlated
    aggregate: the page and its teams in one statement)."""
    uid: Any = care_team.c.user_id
    if db.get_bind().dialect.name == "postgresql":
        agg = func.string_agg(cast(uid, String), ",")
    else:
        agg = func.group_concat(uid, ",")
    return select(agg).where(care_team.c.patient_id == Patient.id).scalar_subquery()


def team_ids_of(csv: str | None) -> list[int]:
    """``care_team_csv`` of :func:`search_patient_rows` → sorted ids."""
    return sorted(int(x) for x in csv.split(",")) if csv else []


def care_team_ids(db: Session, *, patient_ids: Sequence[int]) -> dict[int, list[int]]:
    """Care-team user ids per patient, in one query (lists need no User objects)."""
    out: dict[int, list[int]] = {pid: [] for pid in patient_ids}
    if patient_ids:
        rows = db.execute(
            select(care_team.c.patient_id, care_team.c.user_id)
            .where(care_team.c.patient_id.in_(list(patient_ids)))
            .order_by(care_team.c.user_id)
        )
        for pid, uid in rows:
            out[pid].append(uid)
    return out


def _care_team_users(db: Session, ids: Iterable[int]) -> list[User]:
    wanted = sorted(set(ids))
    if not wanted:
        return []
    users = list(db.scalars(select(User).where(User.id.in_(wanted))).all())
    found = {u.id for u in users if u.role == "therapist" and u.is_active}
    bad = [i for i in wanted if i not in found]
    if bad:
        raise ValueError(f"care_team_ids: {bad} are not active therapists")
    return users


def create_patient(db: Session, *, user: User, data: Mapping[str, Any]) -> Patient:
    data = dict(data)
    team_ids = set(data.pop("care_team_ids", []) or [])
    if user.role == "therapist":
        team_ids.add(user.id)
    if db.scalar(select(Patient.id).where(Patient.mrn == data["mrn"])) is not None:
        raise ConflictError(f"a patient with MRN {data['mrn']!r} exists")
    patient = Patient(**data, created_by_id=user.id)
    patient.care_team = _care_team_users(db, team_ids)
    db.add(patient)
    db.flush()
    return patient


def check_version(current: int, if_match: int | None) -> None:
    if if_match is not None and if_match != current:
        raise PreconditionFailed(
            f"version {if_match} is not current (now {current}); re-read and retry"
        )


def update_patient(
    db: Session, *, patient: Patient, changes: Mapping[str, Any], if_match: int | None
) -> Patient:
    check_version(patient.version, if_match)
    changes = dict(changes)
    if "care_team_ids" in changes:
        patient.care_team = _care_team_users(db, changes.pop("care_team_ids") or [])
    if "mrn" in changes and changes["mrn"] != patient.mrn:
        clash = db.scalar(select(Patient.id).where(Patient.mrn == changes["mrn"]))
        if clash is not None:
            raise ConflictError(f"a patient with MRN {changes['mrn']!r} exists")
    for key, value in changes.items():
        setattr(patient, key, value)
    patient.updated_at = utcnow()  # always an UPDATE of the row: bumps the version
    db.flush()  # the version_id_col UPDATE ... WHERE version = :old refuses a lost update
    return patient


def delete_patient(db: Session, *, patient: Patient) -> None:
    n = db.scalar(
        select(func.count(TherapySession.id)).where(TherapySession.patient_id == patient.id)
    )
    if n:
        raise ConflictError(f"patient {patient.id} has {n} sessions; records are kept")
    db.delete(patient)
    db.flush()


def age_years(birth_date: date, today: date | None = None) -> int:
    today = today or date.today()
    years = (
        today.year
        - birth_date.year
        - ((today.month, today.day) < (birth_date.month, birth_date.day))
    )
    return min(max(years, 0), 90)


# ---------------------------------------------------------------- plans

PLAN_SORT_FIELDS: dict[str, Any] = {
    "id": TherapyPlan.id,
    "name": TherapyPlan.name,
    "created_at": TherapyPlan.created_at,
    "updated_at": TherapyPlan.updated_at,
}


def check_mode_parameters(mode: str, parameters: Mapping[str, Any]) -> None:
    """The therapy domain's own check of a mode's parameters (ValueError naming the field):
    every name in ``therapy.parameters``' registry, each value in its range."""
    from therapy.modes import mode_parameters
    from therapy.parameters import check_parameter_names

    check_parameter_names(parameters)  # "parameters: unknown key ..."
    try:
        mode_parameters(mode, parameters)
    except ValueError as exc:
        raise ValueError(f"parameters: {exc}") from exc


def _check_progression(
    parameters: Mapping[str, Any], progression: Sequence[Mapping[str, Any]]
) -> None:
    for i, rule in enumerate(progression):
        value = parameters.get(rule["parameter"])
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(
                f"progression[{i}].parameter: {rule['parameter']!r} is not a numeric parameter"
            )
        lo, hi = rule.get("min"), rule.get("max")
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"progression[{i}]: min > max")


def get_plan(db: Session, *, user: User, plan_id: int) -> TherapyPlan:
    plan = db.scalar(
        select(TherapyPlan)
        .where(TherapyPlan.id == plan_id)
        .where(TherapyPlan.patient_id.in_(visible_patients(user).with_only_columns(Patient.id)))
    )
    if plan is None:
        raise LookupError(f"plan {plan_id} not found")
    return plan


def search_plans(
    db: Session,
    *,
    user: User,
    patient_id: int | None = None,
    q: str | None = None,
    active: bool | None = None,
    sort: Sequence[str] = ("-created_at",),
    limit: int = 50,
    offset: int = 0,
) -> tuple[list[TherapyPlan], int]:
    stmt = select(TherapyPlan).where(
        TherapyPlan.patient_id.in_(visible_patients(user).with_only_columns(Patient.id))
    )
    if patient_id is not None:
        stmt = stmt.where(TherapyPlan.patient_id == patient_id)
    if q:
        stmt = stmt.where(func.lower(TherapyPlan.name).like(f"%{q.lower()}%"))
    if active is not None:
        stmt = stmt.where(TherapyPlan.active == active)
    return _page(db, stmt, sort, PLAN_SORT_FIELDS, limit, offset)


def create_plan(db: Session, *, user: User, data: Mapping[str, Any]) -> TherapyPlan:
    get_patient(db, user=user, patient_id=data["patient_id"])
    _check_progression(data.get("parameters") or {}, data.get("progression") or [])
    check_mode_parameters(data["mode"], data.get("parameters") or {})
    plan = TherapyPlan(**data, created_by_id=user.id)
    db.add(plan)
    db.flush()
    return plan


def update_plan(
    db: Session, *, plan: TherapyPlan, changes: Mapping[str, Any], if_match: int | None
) -> TherapyPlan:
    check_version(plan.version, if_match)
    params = changes.get("parameters", plan.parameters)
    progression = changes.get("progression", plan.progression)
    _check_progression(params or {}, progression or [])
    check_mode_parameters(changes.get("mode", plan.mode), params or {})
    duration = changes.get("duration_s", plan.duration_s)
    strides = changes.get("strides", plan.strides)
    if duration is None and strides is None:
        raise ValueError("duration_s or strides: a plan needs one")
    for key, value in changes.items():
        setattr(plan, key, value)
    plan.updated_at = utcnow()
    db.flush()
    return plan


def delete_plan(db: Session, *, plan: TherapyPlan) -> None:
    db.delete(plan)  # sessions keep their plan snapshot (plan_id becomes NULL)
    db.flush()


def progressed_parameters(plan: TherapyPlan, n_previous_sessions: int) -> dict[str, Any]:
    """The plan's parameters after ``n_previous_sessions`` steps of its progression rules."""
    params = dict(plan.parameters or {})
    for rule in plan.progression or []:
        name = rule["parameter"]
        base = params.get(name)
        if isinstance(base, bool) or not isinstance(base, int | float):
            continue
        value = float(base) + float(rule["step_per_session"]) * n_previous_sessions
        if rule.get("min") is not None:
            value = max(value, float(rule["min"]))
        if rule.get("max") is not None:
            value = min(value, float(rule["max"]))
        params[name] = value
    return params


# ---------------------------------------------------------------- sessions

SESSION_SORT_FIELDS: dict[str, Any] = {
    "id": TherapySession.id,
    "created_at": TherapySession.created_at,
    "started_at": TherapySession.started_at,
    "status": TherapySession.status,
}

#: Allowed transitions: action → (from statuses, to status).
TRANSITIONS: dict[str, tuple[frozenset[str], str]] = {
    "start": (frozenset({"scheduled"}), "running"),
    "pause": (frozenset({"running"}), "paused"),
    "resume": (frozenset({"paused"}), "running"),
    "stop": (frozenset({"running", "paused"}), "stopped"),
    "estop": (frozenset({"running", "paused"}), "estopped"),
    "complete": (frozenset({"running", "paused"}), "completed"),
    "interrupt": (frozenset({"running", "paused"}), "interrupted"),
}


def get_session(db: Session, *, user: User, session_id: int) -> TherapySession:
    row = db.scalar(
        select(TherapySession)
        .where(TherapySession.id == session_id)
        .where(TherapySession.patient_id.in_(visible_patients(user).with_only_columns(Patient.id)))
    )
    if row is None:
        raise LookupError(f"session {session_id} not found")
    return row


def search_sessions(
    db: Session,
    *,
    user: User,
    patient_id: int | None = None,
    status: str | None = None,
    device: str | None = None,
    sort: Sequence[str] = ("-created_at",),
    limit: int = 50,
    offset: int = 0,
) -> tuple[list[TherapySession], int]:
    stmt = select(TherapySession).where(
        TherapySession.patient_id.in_(visible_patients(user).with_only_columns(Patient.id))
    )
    if patient_id is not None:
        stmt = stmt.where(TherapySession.patient_id == patient_id)
    if status:
        stmt = stmt.where(TherapySession.status == status)
    if device:
        stmt = stmt.where(TherapySession.device == device)
    return _page(db, stmt, sort, SESSION_SORT_FIELDS, limit, offset)


def create_session(db: Session, *, user: User, data: Mapping[str, Any]) -> TherapySession:
    plan: TherapyPlan | None = None
    if data.get("plan_id") is not None:
        plan = get_plan(db, user=user, plan_id=data["plan_id"])
        if not plan.active:
            raise ConflictError(f"plan {plan.id} is not active")
        if data.get("patient_id") is not None and data["patient_id"] != plan.patient_id:
            raise ValueError("patient_id: differs from the plan's patient")
        n_prev = db.scalar(
            select(func.count(TherapySession.id)).where(TherapySession.plan_id == plan.id)
        )
        params = progressed_parameters(plan, int(n_prev or 0))
        params.update(data.get("parameters") or {})
        snapshot = {
            "plan_id": plan.id,
            "plan_name": plan.name,
            "mode": data.get("mode") or plan.mode,
            "trajectory": data.get("trajectory") or plan.trajectory,
            "parameters": params,
            "duration_s": data.get("duration_s") or plan.duration_s,
            "strides": data.get("strides") or plan.strides,
            "session_number": int(n_prev or 0) + 1,
        }
        device = data.get("device") or plan.device
        patient_id = plan.patient_id
    else:
        patient_id = data["patient_id"]
        get_patient(db, user=user, patient_id=patient_id)
        params = dict(data.get("parameters") or {})
        snapshot = {
            "plan_id": None,
            "mode": data["mode"],
            "trajectory": data["trajectory"],
            "parameters": params,
            "duration_s": data.get("duration_s"),
            "strides": data.get("strides"),
        }
        device = data["device"]
    check_mode_parameters(str(snapshot["mode"]), params)
    row = TherapySession(
        patient_id=patient_id,
        therapist_id=user.id,
        plan_id=plan.id if plan else None,
        device=device,
        plan_snapshot=snapshot,
        parameters=dict(params),
        status="scheduled",
    )
    db.add(row)
    db.flush()
    return row


def transition(db: Session, *, session_id: int, action: str) -> str:
    """Atomically move a session along the status machine; returns the new status.

    One ``UPDATE ... WHERE status IN (allowed)``: two concurrent requests cannot both win.
    """
    allowed, target = TRANSITIONS[action]
    now = utcnow()
    values: dict[str, Any] = {"status": target, "version": TherapySession.version + 1}
    if action == "start":
        values["started_at"] = now
    if target in TERMINAL_STATUSES:
        values["ended_at"] = now
    result = db.execute(
        update(TherapySession)
        .where(TherapySession.id == session_id, TherapySession.status.in_(allowed))
        .values(**values)
        .execution_options(synchronize_session=False)
    )
    if result.rowcount != 1:  # type: ignore[attr-defined]
        current = db.scalar(select(TherapySession.status).where(TherapySession.id == session_id))
        raise ConflictError(
            f"cannot {action} a session that is {current}"
            f" (allowed from: {', '.join(sorted(allowed))})"
        )
    db.expire_all()
    return target


def revert_start(db: Session, *, session_id: int) -> None:
    """A start the runner refused: the session never ran, so it is scheduled again."""
    db.execute(
        update(TherapySession)
        .where(TherapySession.id == session_id, TherapySession.status == "running")
        .values(status="scheduled", started_at=None, version=TherapySession.version + 1)
        .execution_options(synchronize_session=False)
    )
    db.expire_all()


def add_event(
    db: Session,
    *,
    session_id: int,
    kind: str,
    user: User | None = None,
    t_s: float | None = None,
    data: Mapping[str, Any] | None = None,
) -> SessionEvent:
    ev = SessionEvent(
        session_id=session_id,
        kind=kind[:32],
        user_id=user.id if user else None,
        t_s=t_s,
        data=dict(data or {}),
    )
    db.add(ev)
    db.flush()
    return ev


def list_events(db: Session, *, session_id: int) -> list[SessionEvent]:
    return list(
        db.scalars(
            select(SessionEvent)
            .where(SessionEvent.session_id == session_id)
            .order_by(SessionEvent.id)
        ).all()
    )


def session_with_events(
    db: Session, row: TherapySession, *, attempts: int = 5
) -> tuple[TherapySession, list[SessionEvent]]:
    """The session row and its events as one consistent picture.

    Under READ COMMITTED (PostgreSQL) two statements can straddle a commit: the row read
    before the runner's ``finish_session`` and its ``finished`` event after it, i.e. an event
    whose summary is not there yet. Read the events between two reads of the row's version and
    retry while the version moved (a seqlock): the row's changes and the events of the same
    transaction are then seen together."""
    events: list[SessionEvent] = []
    for _ in range(max(1, attempts)):
        version = row.version
        events = list_events(db, session_id=row.id)
        fresh = db.scalars(
            select(TherapySession)
            .where(TherapySession.id == row.id)
            .execution_options(populate_existing=True)
        ).one()
        row = fresh
        if fresh.version == version:
            break
    return row, events


def lock_session(db: Session, *, session_id: int) -> TherapySession:
    """The session row as committed now, locked for this transaction (PostgreSQL: ``FOR NO
    KEY UPDATE``, so event rows that reference it can still be inserted; SQLite: the write
    transaction already excludes other writers). Writes based on it cannot meet a stale
    version: nobody else can bump it before this transaction ends."""
    row = db.scalars(
        select(TherapySession)
        .where(TherapySession.id == session_id)
        .with_for_update(key_share=True)
        .execution_options(populate_existing=True)
    ).one_or_none()
    if row is None:
        raise LookupError(f"session {session_id} not found")
    return row


def set_session_parameters(
    db: Session,
    *,
    session: TherapySession,
    parameters: Mapping[str, Any],
    applied_live: bool = False,
) -> TherapySession:
    """Merge ``parameters`` into the session's. ``applied_live``: the runner already applied
    them while the session ran, so they are recorded even if it has ended since."""
    if session.status in TERMINAL_STATUSES and not applied_live:
        raise ConflictError(f"cannot change parameters of a session that is {session.status}")
    merged = dict(session.parameters or {})
    merged.update(parameters)
    session.parameters = merged
    db.flush()
    return session


def delete_session(db: Session, *, session: TherapySession) -> None:
    if session.status != "scheduled":
        raise ConflictError(
            f"only scheduled sessions can be deleted (this one is {session.status})"
        )
    db.delete(session)
    db.flush()


def settle_safety_stop(db: Session, *, session_id: int) -> str | None:
    """The device made itself safe: a running or paused session becomes ``estopped`` now (the
    therapist's own stop or e-stop, already recorded, stays); returns the new status, or None
    when the row had already left running/paused."""
    try:
        return transition(db, session_id=session_id, action="estop")
    except ConflictError:
        return None


def finish_session(
    db: Session,
    *,
    session_id: int,
    status: str,
    report: Mapping[str, Any] | None,
    summary: Mapping[str, Any],
) -> None:
    """The runner says the loop has ended: settle the status, store summary and report."""
    row = db.get(TherapySession, session_id)
    if row is None:
        return
    action = {
        "completed": "complete",
        "stopped": "stop",
        "estopped": "estop",
        "interrupted": "interrupt",
    }[status]
    if row.status not in TERMINAL_STATUSES:
        transition(db, session_id=session_id, action=action)
        row = db.get(TherapySession, session_id)
        assert row is not None
    elif row.status == "stopped" and status == "estopped":
        # The loop e-stopped (a fault) before or while it carried out the stop: the record
        # says what happened to the patient, the more severe outcome.
        row.status = "estopped"
    row.summary = {**(row.summary or {}), **dict(summary)}
    if row.ended_at is None:
        row.ended_at = utcnow()
    if report is not None:
        save_report(db, session_id=session_id, content=report)
    add_event(db, session_id=session_id, kind="finished", data={"status": status})
    db.flush()


def save_report(db: Session, *, session_id: int, content: Mapping[str, Any]) -> Report:
    existing = db.scalar(select(Report).where(Report.session_id == session_id))
    if existing is not None:
        existing.content = dict(content)
        existing.created_at = utcnow()
        db.flush()
        return existing
    row = Report(session_id=session_id, content=dict(content))
    db.add(row)
    db.flush()
    return row


def get_report(db: Session, *, session_id: int) -> Report | None:
    return db.scalar(select(Report).where(Report.session_id == session_id))


def interrupt_orphans(db: Session) -> list[TherapySession]:
    """Sessions a previous server process left running or paused: mark them interrupted."""
    rows = list(
        db.scalars(
            select(TherapySession).where(TherapySession.status.in_(("running", "paused")))
        ).all()
    )
    for row in rows:
        transition(db, session_id=row.id, action="interrupt")
        add_event(db, session_id=row.id, kind="interrupted", data={"reason": "server restart"})
    return [r for r in (db.get(TherapySession, r.id) for r in rows) if r is not None]


# ---------------------------------------------------------------- progress


def flatten_metrics(
    report: Mapping[str, Any], prefix: str = "", depth: int = 0
) -> dict[str, float]:
    """Numeric leaves of a report (dicts only, not per-stride lists), as dotted keys."""
    out: dict[str, float] = {}
    for key, value in report.items():
        name = f"{prefix}{key}"
        if isinstance(value, bool):
            continue
        if isinstance(value, int | float):
            if value == value and abs(value) != float("inf"):
                out[name] = float(value)
        elif isinstance(value, Mapping) and depth < 3:
            out.update(flatten_metrics(value, f"{name}.", depth + 1))
    return out


def patient_progress(
    db: Session, *, patient: Patient
) -> list[tuple[TherapySession, dict[str, float]]]:
    rows = db.execute(
        select(TherapySession, Report)
        .outerjoin(Report, Report.session_id == TherapySession.id)
        .where(TherapySession.patient_id == patient.id)
        .where(TherapySession.status.in_(tuple(TERMINAL_STATUSES)))
        .order_by(TherapySession.started_at.asc().nulls_last(), TherapySession.id)
    ).all()
    return [(s, flatten_metrics(r.content) if r is not None else {}) for s, r in rows]


def trend_per_session(points: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Least-squares slope of each metric against the session index (≥ 2 sessions)."""
    keys = sorted({k for p in points for k in p})
    out: dict[str, float] = {}
    for key in keys:
        xs = [float(i) for i, p in enumerate(points) if key in p]
        ys = [p[key] for p in points if key in p]
        if len(xs) < 2:
            continue
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        sxx = sum((x - mx) ** 2 for x in xs)
        out[key] = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
    return out


def now() -> datetime:
    return utcnow()
