"""The one report builder: a session's report from its plan and its telemetry as stored.

Every caller builds a report here — ``exo simulate``, the session worker when a session ends,
``exo resimulate``, ``exo batch`` and the simulations API — so one session gives one report
whoever ran it. The figures are `therapy.metrics.session_report`'s; this module decides what
the plan contributes (body weight, the device's sliding joints, the tracking-warning settings,
what the report names the session by).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from numpy.typing import ArrayLike

from therapy.metrics import body_weight_from_mass, session_report
from therapy.plan import SessionPlan
from therapy.telemetry import FAULT_NAMES, MODE_NAMES
from therapy.tracking_warning import config_from_parameters

#: Fewer telemetry rows than this make no report (a session stopped at its first ticks).
MIN_REPORT_ROWS = 10


def session_report_for(
    plan: SessionPlan,
    columns: Mapping[str, ArrayLike],
    *,
    estop_at_s: float | None,
    profile: Any = None,
    session_id: int | None = None,
) -> dict[str, Any]:
    """The report of a session of ``plan`` from its telemetry ``columns`` as stored.

    ``estop_at_s``: when an e-stop was asked for (None: none), whose stop the report times.
    ``profile``: the device profile (loaded from ``plan.device`` when not given).
    ``session_id``: the records' id of the session, named in the report's ``meta``.
    The report holds no wall-clock figures: the same plan and seed give the same report."""
    if profile is None:
        from therapy.devices import load_device

        profile = load_device(plan.device)
    body_weight_n = body_weight_from_mass(float(plan.patient["mass_kg"]))
    meta: dict[str, Any] = {
        "plan": plan.to_dict(),
        "report_args": {"estop_at_s": estop_at_s, "body_weight_n": body_weight_n},
    }
    if session_id is not None:
        meta["session_id"] = session_id
    return session_report(
        columns,
        mode_names=MODE_NAMES,
        fault_names=FAULT_NAMES,
        meta=meta,
        estop_at_s=estop_at_s,
        body_weight_n=body_weight_n,
        linear_joints=profile.linear_joint_names(),
        tracking_warning=config_from_parameters(plan.parameters),
    )


def has_enough_rows(columns: Mapping[str, ArrayLike]) -> bool:
    """Whether the telemetry is long enough for a report (`MIN_REPORT_ROWS`)."""
    t = columns.get("t_s")
    return t is not None and len(t) >= MIN_REPORT_ROWS  # type: ignore[arg-type]
