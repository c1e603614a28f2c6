"""What the emulated devices share: a real driver talking to emulated hardware whose motors are
the simulation, with the rest of the body (the other joints, the feet, the harness) read from
the simulator directly."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from therapy.device import DeviceState


def merge_states(
    over_wire: DeviceState, direct: DeviceState, wire_index: NDArray[np.intp]
) -> DeviceState:
    """The device state of an emulated device: the joints the driver reads over its wire
    (``wire_index``: their positions among the simulator's joints) as the driver reports
    them, the others and every other sensor as the simulator has them; time and faults are
    the driver's, then the simulator's."""
    q = direct.q_rad.copy()
    qd = direct.qd_rad_s.copy()
    tau = np.zeros_like(q)
    q[wire_index] = over_wire.q_rad
    qd[wire_index] = over_wire.qd_rad_s
    tau[wire_index] = over_wire.tau_nm
    return DeviceState(
        t_s=over_wire.t_s,
        joint_names=direct.joint_names,
        q_rad=q,
        qd_rad_s=qd,
        tau_nm=tau,
        plantar_n=direct.plantar_n,
        grf_n=direct.grf_n,
        cop_m=direct.cop_m,
        harness_n=direct.harness_n,
        tau_patient_nm=direct.tau_patient_nm,
        faults=over_wire.faults + tuple(direct.faults),
    )
