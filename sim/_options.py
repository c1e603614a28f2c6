"""Keyword options of the simulated exoskeleton, validated once (bad input → ValueError naming
the field)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

SCENARIOS: tuple[str, ...] = (
    "suspended",
    "treadmill",
    "overground",
    "seated",
    "supine",
    "sit-to-stand",
    "hemiplegic",
)

#: Paper 003: the double torsion spring at the knee, K = 22 N·m/rad.
PAPER_003_KNEE_SPRING_NM_PER_RAD = 22.0
#: Paper 004: the back load of the weight-bearing exoskeleton.
PAPER_004_BACK_LOAD_KG = 20.0
#: Paper 000: the body-weight-support harness lets the centre of gravity move ±50 mm.
HARNESS_TRAVEL_M = 0.05


def _num(name: str, value: Any, lo: float, hi: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"{name} must be within {lo:g}..{hi:g}, got {value!r}")
    return v


@dataclass(frozen=True)
class SimOptions:
    """Everything ``SimulatedExo(**options)`` accepts besides device, patient, scenario, seed.

    Noise is the standard deviation of zero-mean Gaussian sensor noise; ``quantisation`` is
    the encoder resolution in counts per joint revolution (0 = off).
    """

    noise_q_rad: float = 0.0
    noise_qd_rad_s: float = 0.0
    noise_force_n: float = 0.0
    quantisation_counts_per_rev: int = 0
    body_weight_support_pct: float | None = None  # None: the scenario's default
    back_load_kg: float = 0.0
    treadmill_speed_m_s: float | None = None
    friction: bool = True
    spring: bool = True
    knee_spring_k_nm_per_rad: float | None = None  # None: profile's, or 003's in sit-to-stand
    harness_stiffness_n_per_m: float | None = None  # None: 10 % body weight per 50 mm travel
    # overground: the patient's trunk balance / crutches keep the pelvis upright
    balance_assist: bool = True
    patient_torque_noise_nm: float = 0.0  # the "random torque noise" of the menagerie test
    contacts: bool = True
    visuals: bool = True  # False: no look-only geoms (headless runs, benchmarks)
    # simulated patient
    strength_pct: float | None = None  # None: 100 %, affected leg in hemiplegic 10 %
    spasticity: float = 0.0  # 0..1: velocity-dependent resistance (0 none, 1 severe)
    fatigue_per_min: float = 0.0  # strength lost per minute of effort, fraction 0..1
    intent: Any = "auto"  # "auto" | "hold" | "gait" | "none" | a Trajectory (sample_into)
    intent_phase_lag_s: float = 0.0
    intent_variability_rad: float = 0.0
    gait_period_s: float | None = None
    gait_speed: str | None = None  # None: "Free" (and no gait pace known, see belt sync)
    # with a known gait pace: the walker's gait intent blends in from the initial pose over
    # this time, and (treadmill/hemiplegic, no treadmill_speed_m_s) the belt, synchronised to
    # the gait, ramps up from 0 with it (the loop trajectory's blend-in is 2 s by default)
    gait_blend_in_s: float = 2.0
    # with a known gait pace: the belt stays at rest this long before its ramp-up (a therapist
    # moves the patient into the gait's start pose first; therapy.treadmill_gait.BeltStart)
    belt_start_s: float = 0.0
    # ... and brakes to rest from this time on the same ramp (the gait slows down with it
    # before the patient is moved back to standing); None: runs until stopped
    belt_stop_at_s: float | None = None

    @classmethod
    def from_kwargs(cls, kwargs: Mapping[str, Any]) -> SimOptions:
        known = {f.name for f in fields(cls)}
        data = dict(kwargs)
        # short spellings from CONTRACTS.md: noise=float|dict, quantisation=bool|int
        noise = data.pop("noise", None)
        if noise is not None:
            if isinstance(noise, Mapping):
                for key in ("q_rad", "qd_rad_s", "force_n"):
                    if key in noise:
                        data[f"noise_{key}"] = noise[key]
                unknown = set(noise) - {"q_rad", "qd_rad_s", "force_n"}
                if unknown:
                    raise ValueError(f"noise: unknown keys {sorted(unknown)}")
            else:
                sd = _num("noise", noise, 0.0, 1.0)
                data.setdefault("noise_q_rad", sd)
                data.setdefault("noise_qd_rad_s", 10.0 * sd)
                data.setdefault("noise_force_n", 1000.0 * sd)
        quant = data.pop("quantisation", None)
        if quant is not None:
            data["quantisation_counts_per_rev"] = (
                (2**14 if quant else 0) if isinstance(quant, bool) else quant
            )
        unknown = set(data) - known
        if unknown:
            raise ValueError(
                f"unknown option(s) {sorted(unknown)}; known: {sorted(known | {'noise', 'quantisation'})}"
            )
        opts = cls(**data)
        opts.validate()
        return opts

    @property
    def gait_pace_known(self) -> bool:
        """True when the session names a gait pace (speed class or stride period)."""
        return self.gait_speed is not None or self.gait_period_s is not None

    def validate(self) -> None:
        _num("noise_q_rad", self.noise_q_rad, 0.0, 1.0)
        _num("noise_qd_rad_s", self.noise_qd_rad_s, 0.0, 100.0)
        _num("noise_force_n", self.noise_force_n, 0.0, 1e4)
        c = self.quantisation_counts_per_rev
        if not isinstance(c, int) or isinstance(c, bool) or not 0 <= c <= 2**32:
            raise ValueError(f"quantisation_counts_per_rev must be an int 0..2**32, got {c!r}")
        if self.body_weight_support_pct is not None:
            _num("body_weight_support_pct", self.body_weight_support_pct, 0.0, 100.0)
        _num("back_load_kg", self.back_load_kg, 0.0, 60.0)
        if self.treadmill_speed_m_s is not None:
            _num("treadmill_speed_m_s", self.treadmill_speed_m_s, 0.0, 3.0)
        _num("gait_blend_in_s", self.gait_blend_in_s, 0.0, 60.0)
        _num("belt_start_s", self.belt_start_s, 0.0, 60.0)
        if self.belt_stop_at_s is not None:
            _num("belt_stop_at_s", self.belt_stop_at_s, 0.0, 1e6)
        if self.knee_spring_k_nm_per_rad is not None:
            _num("knee_spring_k_nm_per_rad", self.knee_spring_k_nm_per_rad, 0.0, 500.0)
        if self.harness_stiffness_n_per_m is not None:
            _num("harness_stiffness_n_per_m", self.harness_stiffness_n_per_m, 10.0, 1e6)
        _num("patient_torque_noise_nm", self.patient_torque_noise_nm, 0.0, 200.0)
        if self.strength_pct is not None:
            _num("strength_pct", self.strength_pct, 0.0, 100.0)
        _num("spasticity", self.spasticity, 0.0, 1.0)
        _num("fatigue_per_min", self.fatigue_per_min, 0.0, 1.0)
        _num("intent_phase_lag_s", self.intent_phase_lag_s, 0.0, 2.0)
        _num("intent_variability_rad", self.intent_variability_rad, 0.0, 0.5)
        if self.gait_period_s is not None:
            _num("gait_period_s", self.gait_period_s, 0.3, 10.0)
        if isinstance(self.intent, str) and self.intent not in ("auto", "hold", "gait", "none"):
            raise ValueError(
                f"intent must be 'auto', 'hold', 'gait', 'none' or a trajectory, got {self.intent!r}"
            )
        if not isinstance(self.intent, str) and not hasattr(self.intent, "sample_into"):
            raise ValueError("intent trajectory must have sample_into(t_s, q, qd, qdd)")
        speeds = ("VerySlow", "Slow", "Free", "Fast", "VeryFast")  # therapy.trajectories
        if self.gait_speed is not None and self.gait_speed not in speeds:
            raise ValueError(
                f"gait_speed must be one of {', '.join(speeds)}, got {self.gait_speed!r}"
            )
        for name in ("friction", "spring", "balance_assist", "contacts", "visuals"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False")
