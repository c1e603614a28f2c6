"""Demo data for ``exo serve --demo``: a therapist, an admin and one patient."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import date

from sqlalchemy import select

from backend.db import crud
from backend.db.engine import Database
from backend.db.models import Patient, User
from backend.security import hash_password

DEMO_THERAPIST = "demo-therapist"
DEMO_ADMIN = "demo-admin"
DEMO_MRN = "DEMO-0001"


@dataclass(frozen=True)
class DemoCredentials:
    therapist_username: str
    therapist_password: str
    admin_username: str
    admin_password: str
    patient_id: int


def _ensure_user(db: object, username: str, role: str, password: str) -> User:
    from sqlalchemy.orm import Session

    assert isinstance(db, Session)
    user = db.scalar(select(User).where(User.username == username))
    if user is None:
        user = crud.create_user(
            db, username=username, password=password, role=role, full_name=username
        )
    else:  # a new password every demo start: the printed one is the one that works
        user.password_hash = hash_password(password)
        user.is_active = True
    return user


def seed_demo(database: Database) -> DemoCredentials:
    """Create (or refresh) the demo users and patient; returns the credentials to print."""
    t_pw, a_pw = secrets.token_urlsafe(9), secrets.token_urlsafe(9)
    with database.session() as db:
        therapist = _ensure_user(db, DEMO_THERAPIST, "therapist", t_pw)
        _ensure_user(db, DEMO_ADMIN, "admin", a_pw)
        db.flush()
        patient = db.scalar(select(Patient).where(Patient.mrn == DEMO_MRN))
        if patient is None:
            patient = crud.create_patient(
                db,
                user=therapist,
                data={
                    "mrn": DEMO_MRN,
                    "first_name": "Demo",
                    "last_name": "Patient",
                    "birth_date": date(1958, 3, 14),
                    "sex": "male",
                    "height_m": 1.75,
                    "mass_kg": 74.0,
                    "affected_side": "right",
                    "diagnosis": "ischaemic stroke, right hemiparesis (demo record)",
                    "notes": "Demo record created by `exo serve --demo`.",
                    "rom_limits_rad": {},
                },
            )
        crud.add_audit(db, action="demo_seed", username="cli", resource_type="patient",
                       resource_id=patient.id)  # fmt: skip
        patient_id = patient.id
    return DemoCredentials(DEMO_THERAPIST, t_pw, DEMO_ADMIN, a_pw, patient_id)
