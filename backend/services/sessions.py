"""Session orchestration: what happens between an API call and the session runner.

Schedule a session from a plan or ad hoc (validated once: the device, its gait defaults, the
scenario, the plan's feasibility for the patient), start it (the row, then the runner), command
it (pause / resume / stop / e-stop / live parameters, each with its event row and audit row),
read its status, and recover the sessions a previous server process left running.

The routes in ``backend/api/routes/sessions.py`` only parse the request, find the rows the
caller may see, call one function here and shape the response. Errors are the records' own:
``crud.ConflictError`` (409), ``crud.PreconditionFailed`` (412), ``ValueError`` (422, names
the field), ``LookupError`` (404).

:func:`validate_plan` is the one place the API reaches the engine's plan check
(``therapy.plan.SessionPlan.from_record``): nothing under ``backend.api`` imports the runner.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import weakref
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from backend.config import Settings
from backend.db import crud
from backend.db.engine import Database
from backend.db.models import (
    TERMINAL_STATUSES,
    Patient,
    SessionEvent,
    TherapyPlan,
    TherapySession,
    User,
)
from backend.services import PatientRecord, SessionHalted, SessionRecord, SessionRunner, SessionSink
from therapy.parameters import check_parameter_names

log = logging.getLogger(__name__)

#: The simulator's scenarios (`sim.SCENARIOS`; kept here so that the API process does not
#: import MuJoCo — tests/backend/test_feasibility_api.py checks the two agree).
SIM_SCENARIOS: tuple[str, ...] = (
    "suspended", "treadmill", "overground", "seated", "supine", "sit-to-stand", "hemiplegic",
)  # fmt: skip
#: The scenario a session runs in when its parameters name none.
DEFAULT_SCENARIO = "treadmill"

#: Live modes of a loop that stopped for safety (`therapy.loop.MODE_CODES`).
HALTED_MODES = frozenset({"estop", "stopping"})

#: The commands that only change the session's status (``crud.transition`` actions).
CONTROL_ACTIONS = ("pause", "resume", "stop")


# -- devices and plans: validated once -------------------------------------------------------
@cache
def device_names() -> tuple[str, ...]:
    from therapy.devices import list_devices

    return tuple(list_devices())


def check_device(name: str) -> None:
    """ValueError (→ 422) naming the choices when ``name`` is not a device profile."""
    names = device_names()
    if name not in names:
        raise ValueError(f"device: unknown {name!r}; choose one of {', '.join(names)}")


def with_gait_defaults(
    device: str, mode: str, trajectory: str, parameters: Mapping[str, Any] | None
) -> dict[str, Any]:
    """A walk in a patient-led mode that names no speed gets the fastest the device's drives
    follow (`therapy.catalogue.walking_speed_for`). A passive gait on the treadmill (the
    default setting) that names no speed gets the device profile's own treadmill defaults (``default_gait_speed``, ``default_belt_adapted``:
    what the dashboard's form fills in), so an API client's plan walks as the form's does
    instead of being refused at the generic ``Free``. Explicit values are kept."""
    from therapy.catalogue import walking_speed_for
    from therapy.devices import load_device
    from therapy.feasibility import LOADED_FEET_BWS_PCT, PATIENT_LED_MODES
    from therapy.plan import SessionPlan

    prm = dict(parameters or {})
    scenario = prm.get("scenario", DEFAULT_SCENARIO)
    if trajectory == "gait" and "speed" not in prm and mode in PATIENT_LED_MODES:
        if scenario in LOADED_FEET_BWS_PCT:  # the patient walks: at a pace the drives follow
            body = SessionPlan().patient  # the plan's reference patient
            prm["speed"] = walking_speed_for(load_device(device), mode, scenario, body)
        return prm
    if (
        trajectory != "gait"
        or mode != "passive"  # the defaults are the passive gait's (feasibility-checked)
        or scenario != DEFAULT_SCENARIO
        or "speed" in prm
    ):
        return prm
    features = load_device(device).features
    if "default_gait_speed" not in features:
        return prm
    prm["speed"] = str(features["default_gait_speed"])
    options = prm.get("trajectory_options")
    named = "belt_adapted" in prm or (isinstance(options, Mapping) and "belt_adapted" in options)
    if features.get("default_belt_adapted") and not named:
        prm["belt_adapted"] = True
    return prm


def check_scenario(parameters: Mapping[str, Any] | None) -> None:
    """ValueError (→ 422) for a ``parameters.scenario`` the simulator does not have."""
    scenario = (parameters or {}).get("scenario")
    if scenario is not None and scenario not in SIM_SCENARIOS:
        raise ValueError(
            f"parameters.scenario must be one of {', '.join(SIM_SCENARIOS)}, got {scenario!r}"
        )


#: The sessions a device offers a body are computed in a helper process (seconds of numpy and
#: Python: in the server's own process they would hold its GIL and slow every request,
#: an e-stop's included), at low priority, two at a time (the device a form opens with and the
#: one the therapist picks next); each body's answers are kept.
_CHOICES_WORKER_NICE = 10
_CHOICES_KEPT = 256
_choices_lock = threading.Lock()
_choices_pool: Any = None
_choices: dict[str, Any] = {}  # key → Future of (offered, withheld)


def _lower_priority() -> None:
    import os

    os.nice(_CHOICES_WORKER_NICE)


def _choices_future(device: str, body: Mapping[str, Any]) -> Any:
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from therapy.catalogue import cached_session_choices

    global _choices_pool
    key = json.dumps([device, dict(body)], sort_keys=True, default=str)
    with _choices_lock:
        fut = _choices.get(key)
        if fut is not None and not (fut.done() and fut.exception() is not None):
            return fut
        if _choices_pool is None:
            _choices_pool = ProcessPoolExecutor(
                max_workers=2, mp_context=get_context("spawn"), initializer=_lower_priority
            )
        fut = _choices_pool.submit(cached_session_choices, device, dict(body))
        if len(_choices) >= _CHOICES_KEPT:
            _choices.pop(next(iter(_choices)))
        _choices[key] = fut
        return fut


def session_choices_for(device: str, patient: Mapping[str, Any]) -> tuple[Any, Any]:
    """(offered, withheld) of `therapy.catalogue.session_choices` for ``device`` and the
    patient's body, from the helper processes (one computation a device and body)."""
    offered, withheld = _choices_future(device, patient).result(timeout=300)
    return offered, withheld


def shutdown_choices_worker() -> None:
    """Stop the helper process (the server's shutdown)."""
    global _choices_pool
    with _choices_lock:
        pool, _choices_pool = _choices_pool, None
        _choices.clear()
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)


def patient_spec(patient: Patient) -> PatientRecord:
    """The patient as the therapy loop needs it (the body, no identity)."""
    return PatientRecord(
        height_m=patient.height_m,
        mass_kg=patient.mass_kg,
        affected_side=patient.affected_side,
        rom_rad={k: [float(v[0]), float(v[1])] for k, v in (patient.rom_limits_rad or {}).items()},
    )


def validate_plan(
    patient: Patient,
    *,
    device: str,
    mode: str,
    trajectory: str,
    parameters: Mapping[str, Any] | None,
    duration_s: float | None,
) -> None:
    """ValueError (→ 422) when the plan cannot run on the device for this patient: a bad field
    (as the session runner would refuse it) or a reference the device cannot follow without a
    fault (`therapy.catalogue.PlanRefusedError`: the reason in a therapist's words, the
    nearest plan that runs, and the engineering detail: joint, needed vs allowed)."""
    from therapy.catalogue import require_runnable
    from therapy.devices import load_device
    from therapy.plan import SessionPlan

    check_scenario(parameters)
    spec = SessionPlan.from_record(
        {
            "device": device,
            "mode": mode,
            "trajectory": trajectory,
            "duration_s": duration_s,
            "parameters": dict(parameters or {}),
            "patient": dict(patient_spec(patient)),
        }
    )
    require_runnable(spec, load_device(device))


# -- schedule and start ----------------------------------------------------------------------
def create(
    db: Session,
    *,
    user: User,
    ip: str,
    data: Mapping[str, Any],
    patient: Patient,
    plan: TherapyPlan | None = None,
) -> TherapySession:
    """Schedule a session (status ``scheduled``, a ``scheduled`` event, an audit row).

    ``data`` are the fields of ``SessionCreate``; with a ``plan`` its prescription is the
    default of every field the data leave out (progression applied by ``crud``). ``patient``
    is the session's (the plan's) patient, already checked visible to ``user``."""
    fields = dict(data)
    device = fields.get("device")
    if device is not None:
        check_device(device)
        if plan is None and fields.get("mode") is not None and fields.get("trajectory"):
            fields["parameters"] = with_gait_defaults(
                device, fields["mode"], fields["trajectory"], fields.get("parameters")
            )
    if plan is not None:
        validate_plan(
            patient,
            device=device or plan.device,
            mode=fields.get("mode") or plan.mode,
            trajectory=fields.get("trajectory") or plan.trajectory,
            parameters=dict(plan.parameters or {}) | dict(fields.get("parameters") or {}),
            duration_s=(
                fields["duration_s"] if fields.get("duration_s") is not None else plan.duration_s
            ),
        )
    else:
        validate_plan(
            patient,
            device=fields["device"],
            mode=fields["mode"],  # an ad hoc session names them (SessionCreate)
            trajectory=fields["trajectory"],
            parameters=dict(fields.get("parameters") or {}),
            duration_s=fields.get("duration_s"),
        )
    row = crud.create_session(db, user=user, data=fields)
    crud.add_event(db, session_id=row.id, kind="scheduled", user=user)
    _audit(db, user, ip, "create", row.id, detail={"patient_id": row.patient_id})
    return row


def telemetry_dir(settings: Settings, session_id: int) -> Path:
    return (settings.data_dir / "sessions" / str(session_id)).resolve()


def build_spec(row: TherapySession, patient: Patient, settings: Settings) -> SessionRecord:
    """The runner's view of a session: the prescription plus the patient's body, no identity."""
    snap = row.plan_snapshot
    return SessionRecord(
        session_id=row.id,
        device=row.device,
        mode=str(snap["mode"]),
        trajectory=str(snap["trajectory"]),
        parameters=dict(row.parameters or {}),
        duration_s=snap.get("duration_s"),
        strides=snap.get("strides"),
        patient=patient_spec(patient),
        telemetry_dir=str(telemetry_dir(settings, row.id)),
    )


def start(
    db: Session,
    *,
    row: TherapySession,
    user: User,
    ip: str,
    runner: SessionRunner | None,
    sink: SessionSink,
    settings: Settings,
) -> tuple[TherapySession, dict[str, Any] | None]:
    """scheduled → running: the row first (atomic, 409 if illegal), then the runner. A runner
    that cannot start it puts the row back to ``scheduled`` with a ``start_failed`` event
    (ValueError → 422, anything else → 409). Returns the row and its live status."""
    patient = db.get(Patient, row.patient_id)
    assert patient is not None
    spec = build_spec(row, patient, settings)
    crud.transition(db, session_id=row.id, action="start")  # 409 first if illegal
    runner = _require(runner)
    row = _reload(db, row)
    row.telemetry_dir = spec["telemetry_dir"]
    crud.add_event(db, session_id=row.id, kind="start", user=user)
    _audit(db, user, ip, "start", row.id)
    db.commit()
    Path(spec["telemetry_dir"]).mkdir(parents=True, exist_ok=True)
    try:
        runner.start(spec, sink)
    except Exception as exc:
        # Never ran: back to scheduled, with the reason on record.
        db.rollback()
        crud.revert_start(db, session_id=row.id)
        crud.add_event(db, session_id=row.id, kind="start_failed", data={"error": str(exc)[:500]})
        db.commit()
        if isinstance(exc, ValueError):
            raise
        log.exception("session %s: runner could not start", row.id)
        raise crud.ConflictError(f"could not start the session: {exc}") from exc
    return _reload(db, row), runner.live_status(row.id)


# -- commands --------------------------------------------------------------------------------
def control(
    db: Session,
    *,
    action: str,
    row: TherapySession,
    user: User,
    ip: str,
    runner: SessionRunner | None,
) -> TherapySession:
    """pause / resume / stop: the row's transition first (atomic, 409 if illegal), then the
    runner. A session the runner does not know is marked ``interrupted`` (409)."""
    if action not in CONTROL_ACTIONS:
        raise ValueError(f"action must be one of {', '.join(CONTROL_ACTIONS)}, got {action!r}")
    crud.transition(db, session_id=row.id, action=action)  # 409 first if illegal
    runner = _require(runner)
    if action in ("pause", "resume"):
        refuse_if_halted(runner, row.id, action)  # rolled back with the transition
    crud.add_event(db, session_id=row.id, kind=action, user=user)
    _audit(db, user, ip, action, row.id)
    db.commit()  # committed before the runner acts: its sink writes from another thread
    try:
        getattr(runner, action)(row.id)
    except SessionHalted as exc:  # stopped for safety after the check above: undo the resume
        crud.transition(db, session_id=row.id, action="pause")
        crud.add_event(db, session_id=row.id, kind="refused", data={"command": action})
        db.commit()
        raise crud.ConflictError(str(exc)) from exc
    except KeyError as exc:
        if action != "stop":
            crud.transition(db, session_id=row.id, action="interrupt")
            crud.add_event(
                db,
                session_id=row.id,
                kind="interrupted",
                data={"reason": "runner does not know the session"},
            )
            db.commit()
            raise crud.ConflictError(
                "the session is not running in this server; marked interrupted"
            ) from exc
    return _reload(db, row)


def _status_now(db: Session, session_id: int) -> str | None:
    db.expire_all()
    current = db.get(TherapySession, session_id)
    return None if current is None else current.status


def estop(
    db: Session, *, row: TherapySession, user: User, ip: str, runner: SessionRunner | None
) -> TherapySession:
    """Emergency stop: the runner first (it reaches the loop within one tick), then the row
    (→ ``estopped``, 409 when its status does not allow it, audited as refused either way)."""
    reached = False
    db.commit()  # hold no database lock while the runner acts (its sink writes from a thread)
    if runner is not None:
        try:
            runner.estop(row.id)  # safety first: before any database work
            reached = True
        except KeyError:
            pass
    try:
        crud.transition(db, session_id=row.id, action="estop")
    except crud.ConflictError:
        db.rollback()
        if _status_now(db, row.id) == "estopped" and reached:
            # the device had already made itself safe (a fault): the therapist's e-stop still
            # reached the loop and is recorded after the fault, in order
            crud.add_event(
                db,
                session_id=row.id,
                kind="estop",
                user=user,
                data={"source": "api", "reached_runner": True, "after_safety_stop": True},
            )
            _audit(db, user, ip, "estop", row.id, detail={"reached_runner": True})
            db.commit()
            return _reload(db, row)
        _audit(
            db,
            user,
            ip,
            "estop",
            row.id,
            outcome="refused",
            detail={"status": row.status, "reached_runner": reached},
        )
        db.commit()
        raise
    crud.add_event(
        db,
        session_id=row.id,
        kind="estop",
        user=user,
        data={"source": "api", "reached_runner": reached},
    )
    _audit(db, user, ip, "estop", row.id, detail={"reached_runner": reached})
    db.commit()
    return _reload(db, row)


def parameters_etag(parameters: Mapping[str, Any] | None) -> str:
    """A strong entity tag of a session's parameters: their content, so the status, summary
    or version of the row changing (start, pause, the runner's end) leaves it as it is."""
    text = json.dumps(dict(parameters or {}), sort_keys=True, separators=(",", ":"), default=str)
    return '"p-' + hashlib.sha256(text.encode()).hexdigest()[:20] + '"'


def tag_matches(if_match: str, current: str) -> bool:
    """``If-Match`` (RFC 9110: ``*`` or a list of entity tags; strong comparison)."""
    tags = [t.strip() for t in if_match.split(",")]
    bare = current.strip('"')
    return any(t == "*" or t in (current, bare) for t in tags)


class SessionLocks:
    """One lock per session for parameter changes in this process (one server process per
    database): the If-Match check, the runner's change and the row's merge happen as one step,
    and the runner and the record see the changes in the same order."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: weakref.WeakValueDictionary[int, threading.Lock] = (
            weakref.WeakValueDictionary()
        )

    def get(self, session_id: int) -> threading.Lock:
        with self._guard:
            lock = self._locks.get(session_id)
            if lock is None:
                lock = threading.Lock()
                self._locks[session_id] = lock
            return lock


def set_parameters(
    db: Session,
    *,
    row: TherapySession,
    user: User,
    ip: str,
    parameters: Mapping[str, Any],
    if_match: str | None,
    runner: SessionRunner | None,
    locks: SessionLocks,
) -> TherapySession:
    """Change a session's parameters: live (through the runner) while it runs or is paused,
    else stored for its start. Applied and recorded in the order received and never refused
    because the row changed meanwhile (status, summary, version); only ``if_match`` (a
    :func:`parameters_etag`) guards against a concurrent change of the parameters (412)."""
    # Hold no database lock (SQLite: the write gate) while waiting for the session's lock:
    # its holder needs the database to finish.
    db.commit()
    with locks.get(row.id):
        current = crud.lock_session(db, session_id=row.id)  # as committed now, not as read
        if if_match is not None and not tag_matches(if_match, parameters_etag(current.parameters)):
            raise crud.PreconditionFailed(
                "the session's parameters were changed since you read them"
                f" (now {parameters_etag(current.parameters)}); re-read and retry"
            )
        live = current.status in ("running", "paused")
        if current.status in TERMINAL_STATUSES:  # over: nothing to change, whatever the names
            raise crud.ConflictError(
                f"cannot change parameters of a session that is {current.status}"
            )
        if not live:  # stored for the start, where a live-only name would be refused
            check_parameter_names(parameters)
        if live:
            runner = _require(runner)
            refuse_if_halted(runner, row.id, "change parameters")
            # End the transaction first: the runner's reader thread records the worker's
            # events (sink → DB) before it reads the reply this call waits for.
            db.commit()
            try:
                runner.set_parameters(row.id, parameters)  # ValueError → 422, no change
            except SessionHalted as exc:
                raise crud.ConflictError(str(exc)) from exc
            except KeyError as exc:
                raise crud.ConflictError("the session is not running in this server") from exc
            current = crud.lock_session(db, session_id=row.id)
        crud.set_session_parameters(db, session=current, parameters=parameters, applied_live=live)
        crud.add_event(
            db,
            session_id=row.id,
            kind="parameter_change",
            user=user,
            data={"parameters": dict(parameters)},
        )
        _audit(db, user, ip, "parameter_change", row.id, detail={"parameters": sorted(parameters)})
        db.commit()  # under the lock: the next change's If-Match check sees this one
    return current


def refuse_if_halted(runner: SessionRunner, session_id: int, what: str) -> None:
    """409 when the session's loop has stopped for safety (a fault or an e-stop): it cannot be
    paused, resumed or changed any more, whatever its row still says until the runner ends."""
    live = runner.live_status(session_id) or {}
    if live.get("mode") in HALTED_MODES:
        cause = live.get("fault") or "e-stop"
        raise crud.ConflictError(
            f"the session has stopped for safety ({cause}) at t = {live.get('t_s', 0.0):.2f} s;"
            f" it cannot {what}: it ends after its hold"
        )


# -- status and recovery ---------------------------------------------------------------------
def status(
    db: Session, *, row: TherapySession, user: User, ip: str, runner: SessionRunner | None
) -> tuple[TherapySession, dict[str, Any] | None, list[SessionEvent]]:
    """The row as committed, the runner's live figures (None when it is not running it) and
    the session's events; audited as a read."""
    live = runner.live_status(row.id) if runner is not None else None
    row, events = crud.session_with_events(db, row)
    _audit(db, user, ip, "read", row.id)
    return row, live, list(events)


def recover_orphans(database: Database, runner: SessionRunner | None) -> list[int]:
    """Sessions left running/paused by a previous process → ``interrupted`` + what the runner
    recovered of their telemetry. Returns their ids."""
    with database.session() as db:
        rows = crud.interrupt_orphans(db)
        orphans = [(r.id, r.telemetry_dir) for r in rows]
    for session_id, directory in orphans:
        if runner is None or not directory:
            continue
        try:
            recovered = runner.recover(session_id, directory)
        except Exception as exc:
            log.exception("session %s: recovery failed", session_id)
            recovered = {"recovery_error": f"{type(exc).__name__}: {exc}"}
        from backend.db.session_sink import _jsonable

        clean = _jsonable(recovered)
        report = clean.pop("report", None)
        with database.session() as db:
            crud.finish_session(
                db,
                session_id=session_id,
                status="interrupted",
                report=report if isinstance(report, dict) else None,
                summary={"recovered": True, **clean},
            )
    return [sid for sid, _ in orphans]


# -- helpers ---------------------------------------------------------------------------------
def _require(runner: SessionRunner | None) -> SessionRunner:
    if runner is None:
        raise crud.ConflictError("no session runner in this server (started without one)")
    return runner


def _reload(db: Session, row: TherapySession) -> TherapySession:
    db.refresh(row)
    return row


def _audit(
    db: Session,
    user: User,
    ip: str,
    action: str,
    session_id: int,
    *,
    outcome: str = "success",
    detail: dict[str, Any] | None = None,
) -> None:
    crud.add_audit(
        db,
        action=action,
        user=user,
        username="",
        resource_type="session",
        resource_id=session_id,
        outcome=outcome,
        ip=ip,
        detail=detail,
    )
