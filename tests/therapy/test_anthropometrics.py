"""Segment parameters: paper 002's Table 7, the thigh choice, paper 001's label fix, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from therapy.anthropometrics import (
    METHODS,
    TABLE7_THIGH_DENSITY_G_CM3,
    THESIS_THIGH_DENSITY_G_CM3,
    ankle_height_m,
    body_mass_split_kg,
    segment_parameters,
    thesis_body_specific_gravity,
)

# Table 7 subject: 163 lb, 67 in
H_M, M_KG = 1.7018, 73.95


def test_table7_shank_and_foot_masses() -> None:
    segs = segment_parameters(H_M, M_KG, "thesis")
    assert segs["shank"].mass_kg == pytest.approx(3.48, rel=0.01)
    assert segs["foot"].mass_kg == pytest.approx(0.93, rel=0.01)


def test_table7_lengths_and_coms() -> None:
    segs = segment_parameters(H_M, M_KG, "thesis")
    # Table 7 prints 41 / 48.79 / 25.88 cm; eqs. (13)-(15) give 41.69 / 48.50 / 25.87 cm
    assert segs["thigh"].length_m == pytest.approx(0.245 * H_M)
    assert segs["thigh"].length_m == pytest.approx(0.41, rel=0.02)
    assert segs["shank"].length_m == pytest.approx(0.4879, rel=0.01)
    assert segs["foot"].length_m == pytest.approx(0.2588, rel=0.001)
    assert segs["thigh"].com_m == pytest.approx(0.170, rel=0.01)
    assert segs["shank"].com_m == pytest.approx(0.1892, rel=0.01)
    assert segs["foot"].com_m == pytest.approx(0.115, rel=0.005)
    assert ankle_height_m(H_M, "thesis") == pytest.approx(0.043 * H_M)


def test_table7_inertias_from_radii_of_gyration() -> None:
    # with Table 7's own thigh mass (density 0.874) the inertias are Table 7's
    segs = segment_parameters(H_M, M_KG, "thesis", thigh_density_g_cm3=TABLE7_THIGH_DENSITY_G_CM3)
    assert segs["thigh"].mass_kg == pytest.approx(5.65, rel=0.005)
    # segment frame: (longitudinal, medio-lateral, third)
    expected = {
        "thigh": (0.0151, 0.070, 0.070),
        "shank": (0.0107, 0.0648, 0.0620),
        "foot": (0.001, 0.0037, 0.0041),
    }
    for name, diag in expected.items():
        inertia = segs[name].inertia_kgm2
        assert np.allclose(inertia, np.diag(np.diag(inertia)))
        got = np.diag(inertia)
        tol = [0.05 if v < 0.002 else 0.015 for v in diag]  # 0.001 is printed to 1 digit
        for g, e, t in zip(got, diag, tol, strict=True):
            assert g == pytest.approx(e, rel=t), name


def test_thigh_choice_is_denser_than_water_and_near_standard_tables() -> None:
    b = thesis_body_specific_gravity(H_M, M_KG)
    assert b == pytest.approx(1.0548, abs=1e-3)  # a plausible whole-body specific gravity
    segs = segment_parameters(H_M, M_KG, "thesis")
    thigh = segs["thigh"].mass_kg
    # mass = volume fraction × body volume × density, body volume = M/B
    implied_density = thigh / (0.0922 * M_KG / b)
    assert implied_density == pytest.approx(THESIS_THIGH_DENSITY_G_CM3)
    assert implied_density > 1.0  # Table 7's 0.874 would float
    frac = thigh / M_KG
    winter = segment_parameters(H_M, M_KG, "winter")["thigh"].mass_kg / M_KG
    assert 0.08 < frac < 0.15 and abs(frac - winter) < 0.015
    assert thigh > 5.65 * 1.1  # deliberately not Table 7's implausible value


@pytest.mark.parametrize("method", METHODS)
def test_every_method_is_physical(method: str) -> None:
    segs = segment_parameters(1.75, 75.0, method)
    assert segs["thigh"].mass_kg > segs["shank"].mass_kg > segs["foot"].mass_kg > 0
    for s in segs.values():
        assert 0 < s.com_m < s.length_m
        ev = np.linalg.eigvalsh(s.inertia_kgm2)
        assert ev.min() > 0
        # principal moments of a real body obey the triangle inequality
        assert ev.max() <= ev.sum() - ev.max() + 1e-12
    split = body_mass_split_kg(1.75, 75.0, method)
    assert split["upper_body_kg"] + 2 * split["leg_kg"] == pytest.approx(75.0)
    assert split["upper_body_kg"] > 0.25 * 75.0


def test_baluch_label_fix_thigh_heavier_and_longer_than_shank() -> None:
    segs = segment_parameters(1.6, 65.0, "baluch")
    assert segs["thigh"].mass_kg == pytest.approx(0.2236 * 65.0)
    assert segs["shank"].mass_kg == pytest.approx(0.0878 * 65.0)
    assert segs["thigh"].mass_kg > segs["shank"].mass_kg
    assert segs["thigh"].length_m == pytest.approx(0.26 * 1.6)
    assert segs["shank"].length_m == pytest.approx(0.24 * 1.6)


def test_methods_agree_on_the_distal_segments() -> None:
    # independent sources: shank and foot within 25 % of Winter's
    w = segment_parameters(1.75, 75.0, "winter")
    for method in ("thesis", "de_leva"):
        s = segment_parameters(1.75, 75.0, method)
        for name in ("shank", "foot"):
            assert s[name].mass_kg == pytest.approx(w[name].mass_kg, rel=0.25), (method, name)
            assert s[name].length_m == pytest.approx(w[name].length_m, rel=0.25), (method, name)


@settings(max_examples=40, deadline=None)
@given(h=st.floats(0.5, 2.5), m=st.floats(10.0, 300.0), k=st.floats(0.5, 2.0))
def test_scaling_laws(h: float, m: float, k: float) -> None:
    """Table methods: mass ∝ body mass, length ∝ height, inertia ∝ m·L²."""
    a = segment_parameters(h, m, "winter")["shank"]
    m2 = min(max(m * k, 10.0), 300.0)
    b = segment_parameters(h, m2, "winter")["shank"]
    assert b.mass_kg / a.mass_kg == pytest.approx(m2 / m)
    assert b.length_m == pytest.approx(a.length_m)
    assert np.allclose(b.inertia_kgm2, a.inertia_kgm2 * m2 / m)


@pytest.mark.parametrize(
    ("height", "mass", "field"),
    [
        (0.49, 70.0, "height_m"),
        (2.51, 70.0, "height_m"),
        (math.nan, 70.0, "height_m"),
        (math.inf, 70.0, "height_m"),
        ("tall", 70.0, "height_m"),
        (1.7, 9.9, "mass_kg"),
        (1.7, 300.1, "mass_kg"),
        (1.7, math.nan, "mass_kg"),
        (1.7, None, "mass_kg"),
    ],
)
def test_invalid_inputs_name_the_field(height: object, mass: object, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        segment_parameters(height, mass)  # type: ignore[arg-type]


def test_invalid_method_and_density() -> None:
    with pytest.raises(ValueError, match="method"):
        segment_parameters(1.7, 70.0, "dempster-ish")
    with pytest.raises(ValueError, match="thigh_density_g_cm3"):
        segment_parameters(1.7, 70.0, "thesis", thigh_density_g_cm3=math.nan)
    with pytest.raises(ValueError, match="thigh_density_g_cm3"):
        segment_parameters(1.7, 70.0, "winter", thigh_density_g_cm3=1.0)


def test_segment_is_frozen() -> None:
    s = segment_parameters(1.7, 70.0)["thigh"]
    with pytest.raises(AttributeError):
        s.mass_kg = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        s.inertia_kgm2[0, 0] = 1.0
