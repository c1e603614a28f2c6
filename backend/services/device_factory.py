"""THE one place that chooses which ExoDevice runs a session, from ``EXO_DEVICE``.

- ``sim`` (default): ``sim.SimulatedExo`` — MuJoCo patient + exoskeleton on a treadmill.
- ``canopen-emulated``: the CANopen driver against emulated drives on a virtual CAN bus.
- ``canopen``: the CANopen driver on a real bus (settings ``EXO_CAN_*``).
- ``nodh-serial-emulated``: paper 003's NOD-H serial driver against an emulated board on a
  pseudo-terminal whose motors are the simulation (profile ``hemiplegic-2dof`` only).
- ``nodh-serial``: the NOD-H serial driver on the real board (settings ``EXO_NODH_*``).

The hardware branches call the driver package's own ``build_exo(...)``
(``hardware.canopen``, ``hardware.nodh_serial``). Nothing else in ``backend`` builds a device.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from therapy.plan import SessionPlan

from therapy.device import ExoDevice

DEVICE_BACKENDS: tuple[str, ...] = (
    "sim",
    "canopen-emulated",
    "canopen",
    "nodh-serial-emulated",
    "nodh-serial",
)
#: The backends a headless run can use: the simulator itself, or a driver against emulated
#: hardware whose motors are the simulation (no real device is driven headless).
HEADLESS_BACKENDS: tuple[str, ...] = ("sim", "canopen-emulated", "nodh-serial-emulated")
CONTROL_DT_S = 0.001


def check_backend(backend: str) -> str:
    """``backend`` if known, else ValueError naming EXO_DEVICE."""
    if backend not in DEVICE_BACKENDS:
        raise ValueError(
            f"unknown EXO_DEVICE {backend!r}: it must be one of {', '.join(DEVICE_BACKENDS)}"
        )
    return backend


def session_device_args(spec: SessionPlan) -> tuple[dict[str, Any], dict[str, Any]]:
    """(patient, device options) of a ``therapy.plan.SessionPlan``, the same for every entry
    point (server sessions, ``exo simulate``, replays): scenario, friction, the simulated
    patient's strength (relaxed in passive therapy unless given) and walking pace."""
    patient = {
        k: v
        for k, v in spec.patient.items()
        if k in ("height_m", "mass_kg", "affected_side", "rom_rad", "anthropometrics")
    }
    options: dict[str, Any] = dict(spec.sim)
    options.setdefault("scenario", spec.scenario)
    options.setdefault("friction", spec.friction)
    if spec.patient.get("strength_pct") is not None:
        options.setdefault("strength_pct", spec.patient["strength_pct"])
    elif spec.mode == "passive":
        # Passive therapy: the patient is relaxed, both legs (a hemiplegic patient's healthy
        # leg would otherwise hold its pose against the device).
        options.setdefault("strength_pct", 0.0)
        options.setdefault("intent", "none")
    if spec.trajectory == "gait":
        options.setdefault("gait_speed", spec.speed)
        options.setdefault("gait_period_s", spec.period_s)
        _belt_adapted_options(spec, patient, options)
    return patient, options


def _belt_adapted_options(
    spec: SessionPlan, patient: Mapping[str, Any], options: dict[str, Any]
) -> None:
    """A belt-adapted treadmill gait (``trajectory_options`` ``belt_adapted``): the belt runs at
    the speed its stance is solved for, stays at rest while the patient is moved into the
    gait's start pose and stops with the gait before the patient is moved back to standing
    (``therapy.treadmill_gait.belt_timing``: the loop's trajectory uses the same numbers)."""
    from therapy.treadmill_gait import belt_timing, stance_speed_m_s, uses_treadmill_gait

    opts = (spec.parameters or {}).get("trajectory_options")
    if not uses_treadmill_gait(spec.trajectory, str(options.get("scenario")), opts):
        return
    pose_s, _ramp_s, stop_s = belt_timing(spec.sim, spec.duration_s, spec.period_s)
    options.setdefault("belt_start_s", pose_s)
    options.setdefault("belt_stop_at_s", stop_s)
    options.setdefault(
        "treadmill_speed_m_s",
        stance_speed_m_s(spec.device, patient, speed=spec.speed, period_s=spec.period_s),
    )


def make_session_device(spec: SessionPlan, backend: str = "sim") -> ExoDevice:
    """The device of a ``therapy.plan.SessionPlan`` on ``backend``."""
    patient, options = session_device_args(spec)
    return make_device(
        backend,
        profile=spec.device,
        patient=patient,
        dt_s=spec.dt_s,
        seed=spec.seed,
        options=options,
    )


def make_device(
    backend: str,
    *,
    profile: str,
    patient: Mapping[str, Any],
    dt_s: float = CONTROL_DT_S,
    seed: int = 0,
    options: Mapping[str, Any] | None = None,
) -> ExoDevice:
    """Build (not start) the device of one session.

    ``profile`` is a device profile name (``therapy.devices.list_devices()``), ``patient`` the
    session's ``PatientRecord``, ``options`` backend-specific (e.g. ``sim`` scenario options from
    the plan's parameters: ``body_weight_support_pct``, ``treadmill_speed_m_s``...).
    """
    check_backend(backend)
    opts = dict(options or {})
    if backend == "sim":
        from sim import SimulatedExo  # MuJoCo is imported only in the worker process

        scenario = opts.pop("scenario", "treadmill")
        device: ExoDevice = SimulatedExo(
            device=profile, patient=dict(patient), scenario=scenario, seed=seed, dt_s=dt_s, **opts
        )
        return device
    if backend in ("nodh-serial", "nodh-serial-emulated"):
        # Serial settings from EXO_NODH_*; emulated = the simulation behind an emulated board.
        from hardware.nodh_serial import build_exo as build_nodh_exo

        nodh_device: ExoDevice = build_nodh_exo(
            profile,
            patient=dict(patient),
            dt_s=dt_s,
            emulated=backend == "nodh-serial-emulated",
            seed=seed,
            **opts,
        )
        return nodh_device
    # EXO_DEVICE=canopen | canopen-emulated: bus settings from EXO_CAN_*; emulated = the
    # simulation behind emulated CiA 402 drives.
    from hardware.canopen import build_exo

    hw_device: ExoDevice = build_exo(
        profile,
        patient=dict(patient),
        dt_s=dt_s,
        emulated=backend == "canopen-emulated",
        seed=seed,
        **opts,
    )
    return hw_device
