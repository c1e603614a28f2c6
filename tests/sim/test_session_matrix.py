"""A sample of the sessions the dashboard offers, each run for 60 s on the simulator: every one
completes without a stop (benchmarks/bench_session_matrix.py runs all of them).

The sample is fixed (so a failure reproduces) and covers every device and every mode, the
walking modes on their loaded feet at the speeds offered, and the ends of the patient range
(1.50 m / 45 kg / 10 % strength, 1.95 m / 110 kg / 100 %). The whole matrix does not pass
yet: what fails is listed in docs/LIMITATIONS.md."""

from __future__ import annotations

import pytest

from therapy.catalogue import Choice, session_choices
from therapy.devices import load_device

SECONDS = 60.0
SMALL_WEAK = {"height_m": 1.50, "mass_kg": 45.0, "affected_side": "left", "strength_pct": 10.0}
MIDDLE = {"height_m": 1.70, "mass_kg": 70.0, "affected_side": "left", "strength_pct": 50.0}
TALL_STRONG = {"height_m": 1.95, "mass_kg": 110.0, "affected_side": "right", "strength_pct": 100.0}

#: (device, choice, patient): the faults users met first (the ankle's speed in active-assist on
#: the treadmill, the mirrored knee on the hemiplegic setting), then one per device and mode.
SAMPLE: tuple[tuple[str, Choice, dict[str, object]], ...] = (
    ("treadmill-3dof", Choice("treadmill", "gait", "active-assist", "VerySlow", True), TALL_STRONG),
    ("hemiplegic-2dof", Choice("hemiplegic", "gait", "mirror", "VerySlow"), MIDDLE),
    ("full-7dof", Choice("treadmill", "gait", "active-assist", "VerySlow", True), SMALL_WEAK),
    ("full-7dof", Choice("treadmill", "gait", "passive", "VerySlow", True), TALL_STRONG),
    ("hiprot-4dof", Choice("treadmill", "gait", "active-resist", "VerySlow"), TALL_STRONG),
    ("loadcarry-2dof", Choice("overground", "gait", "active-assist", "Free"), TALL_STRONG),
    ("loadcarry-2dof", Choice("seated", "exercise", "active-assist"), SMALL_WEAK),
    ("hiprot-4dof", Choice("suspended", "gait", "passive", "Free"), SMALL_WEAK),
    # the matrix's mirror stops, on the speed governor's torque rate (therapy.safety
    # GOVERNOR_RATE_FACTOR): the ankle 6.8 s in, the knee 22 s in
    ("hiprot-4dof", Choice("treadmill", "gait", "mirror", "VerySlow"), MIDDLE),
    ("loadcarry-2dof", Choice("overground", "gait", "mirror", "Free"), SMALL_WEAK),
)


@pytest.mark.parametrize(
    ("device", "choice", "patient"),
    SAMPLE,
    ids=[f"{d}-{c.scenario}-{c.mode}-{c.speed or c.trajectory}" for d, c, _ in SAMPLE],
)
def test_an_offered_session_runs_to_its_end(
    device: str, choice: Choice, patient: dict[str, object]
) -> None:
    from benchmarks.bench_session_matrix import run_one

    profile = load_device(device)
    offered, _ = session_choices(profile, patient, modes=(choice.mode,))
    assert choice in offered, f"the sample's choice is no longer offered: {choice}"
    result = run_one(device, choice, dict(patient), SECONDS)
    assert result["status"] == "completed", result
    assert result["sim_s"] >= SECONDS - 0.01, result
