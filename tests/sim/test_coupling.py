"""Paper 002's knee displacement: the simulated prismatic joint follows the profile's curve."""

from __future__ import annotations

import numpy as np

import sim

PATIENT = {"height_m": 1.70, "mass_kg": 70.0}


def test_knee_displacement_follows_the_profile_curve_under_load() -> None:
    """Knee motors swinging the suspended legs 0…60°: the displacement joint equals
    ``profile.knee_displacement_m(q_knee)`` to 5 µm (measured 2.1 µm; the quartic fit alone is 51 µm off and
    the former soft coupling sagged 0.3 mm)."""
    exo = sim.SimulatedExo("full-7dof", PATIENT, "suspended", intent="none", friction=False)
    names = exo.joint_names
    qa = {n: int(exo.model.joint(n).qposadr[0]) for n in names}
    knee_cmd = np.array([n.endswith("knee_flexion") for n in exo.actuated_joint_names], float)
    worst = 0.0
    seen = []
    exo.start()
    for i in range(3000):
        exo.command(knee_cmd * 30.0 * np.sin(i * 0.003))
        exo.advance()
        for side in ("left", "right"):
            q = exo.data.qpos[qa[f"{side}_knee_flexion"]]
            disp = exo.data.qpos[qa[f"{side}_knee_displacement"]]
            worst = max(worst, abs(disp - float(exo.profile.knee_displacement_m(q))))
            seen.append(q)
    assert np.ptp(seen) > np.radians(40.0)  # the knees really moved through the curve
    assert worst < 5e-6
