"""MuJoCo simulation of an exoskeleton and the patient inside it (implements ExoDevice).

``SimulatedExo(device, patient, scenario, seed, dt_s, **options)`` builds a readable MJCF from a
``therapy.devices`` profile and the patient's anthropometrics (``write_mjcf`` writes it to a
folder: ``exo.xml`` + ``scene.xml``), and steps it one control period per ``advance()``.
"""

import therapy  # noqa: F401, I001  (first: its BLAS thread default must precede numpy)
from sim._exo import SimulatedExo, build_spec, write_mjcf
from sim._mjcf import ModelSpec
from sim._options import (
    PAPER_003_KNEE_SPRING_NM_PER_RAD,
    PAPER_004_BACK_LOAD_KG,
    SCENARIOS,
    SimOptions,
)
from sim._patient import HoldPose, OffsetIntent, RecordedIntent, SimulatedPatient

__all__ = [
    "PAPER_003_KNEE_SPRING_NM_PER_RAD",
    "PAPER_004_BACK_LOAD_KG",
    "SCENARIOS",
    "HoldPose",
    "OffsetIntent",
    "RecordedIntent",
    "ModelSpec",
    "SimOptions",
    "SimulatedExo",
    "SimulatedPatient",
    "build_spec",
    "write_mjcf",
]
