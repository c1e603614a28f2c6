"""Exports read back: OpenSim Storage (.mot/.sto) by a strict parser, C3D by the c3d library,
CSV / Parquet by pyarrow; researcher exports carry no identity."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping
from typing import Any

import c3d
import numpy as np
import pyarrow.parquet as pq
import pytest

from backend.services import exports as ex
from tests.backend.test_runner_support import SineLoop, _NullDevice

PATIENT = {
    "id": 42,
    "mrn": "MRN-778899",
    "first_name": "Johanna",
    "last_name": "Quistgaard",
    "birth_date": "1951-03-17",
    "sex": "female",
    "height_m": 1.68,
    "mass_kg": 64.0,
    "affected_side": "left",
    "diagnosis": "stroke",
    "notes": "prefers mornings; daughter Ingrid Quistgaard drives",
}
INFO = {"session": {"id": 9, "patient_id": 42, "status": "completed"}, "patient": PATIENT}
IDENTITY = (b"MRN-778899", b"Johanna", b"Quistgaard", b"1951-03-17", b"Ingrid")


def _session_columns(seconds: float = 2.0) -> dict[str, Any]:
    """Telemetry of a short session from the test loop, plus a hip-abduction joint and a
    prismatic knee displacement so every OpenSim mapping and skip is exercised."""
    loop = SineLoop({"duration_s": seconds, "parameters": {"amplitude_rad": 0.6}}, _NullDevice())
    rows = []
    while not loop.finished:
        rows.append(loop.step())
    cols: dict[str, Any] = {k: np.array([r[k] for r in rows]) for k in loop.columns}
    t = cols["t_s"]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        cols[f"q_rad.{side}_hip_abduction"] = sign * 0.1 * np.sin(3 * t)
        cols[f"q_rad.{side}_ankle_pronation"] = 0.05 * np.cos(2 * t)
        cols[f"q_rad.{side}_knee_displacement"] = 0.002 * np.sin(t)
        cols[f"tau_device_nm.{side}_hip_abduction"] = 5.0 * np.cos(t)
    return cols


# -- a strict reader of OpenSim's Storage format (OpenSim 4: STOFileAdapter / Storage) --------
def parse_opensim_storage(text: str) -> tuple[dict[str, str], list[str], np.ndarray]:
    lines = text.split("\n")
    assert lines[-1] == "", "file must end with a newline"
    lines = lines[:-1]
    name = lines[0]
    assert name and "=" not in name, "first line is the name"
    header: dict[str, str] = {}
    i = 1
    while lines[i] != "endheader":
        line = lines[i]
        assert line == line.strip(), f"stray whitespace in header line {line!r}"
        if not line.startswith("#"):
            key, sep, value = line.partition("=")
            assert sep and key and value, f"header line is not key=value: {line!r}"
            assert key not in header, f"duplicate header key {key}"
            header[key] = value
        i += 1
        assert i < len(lines), "no endheader"
    assert header.get("version") == "1"
    assert header.get("inDegrees") in ("yes", "no")
    n_rows, n_cols = int(header["nRows"]), int(header["nColumns"])
    labels = lines[i + 1].split("\t")
    assert labels[0] == "time"
    assert len(labels) == n_cols and len(set(labels)) == n_cols
    assert all(lab and not any(c.isspace() for c in lab) for lab in labels)
    body = lines[i + 2 :]
    assert len(body) == n_rows, f"nRows={n_rows} but {len(body)} data rows"
    data = np.array([[float(v) for v in row.split("\t")] for row in body])
    assert data.shape == (n_rows, n_cols)
    assert np.all(np.isfinite(data))
    assert np.all(np.diff(data[:, 0]) > 0), "time must increase strictly"
    return header, labels, data


def test_mot_is_valid_opensim_storage_in_degrees_with_opensim_names() -> None:
    cols = _session_columns()
    header, labels, data = parse_opensim_storage(ex.to_mot(cols).decode())
    assert header["inDegrees"] == "yes"
    for side in "lr":
        for coord in (
            "hip_flexion",
            "hip_adduction",
            "knee_angle",
            "ankle_angle",
            "subtalar_angle",
        ):
            assert f"{coord}_{side}" in labels
    assert not any("displacement" in lab for lab in labels), "no OpenSim coordinate for it"
    got = dict(zip(labels, data.T, strict=True))
    np.testing.assert_allclose(got["time"], cols["t_s"], atol=1e-9)
    # degrees, same sign for flexion; abduction → adduction and pronation → subtalar flip sign
    np.testing.assert_allclose(
        got["knee_angle_r"], np.degrees(cols["q_rad.right_knee_flexion"]), rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(
        got["hip_adduction_l"], -np.degrees(cols["q_rad.left_hip_abduction"]), atol=1e-6
    )
    np.testing.assert_allclose(
        got["subtalar_angle_r"], -np.degrees(cols["q_rad.right_ankle_pronation"]), atol=1e-6
    )
    assert 25 < np.max(np.abs(got["hip_flexion_r"])) < 40  # 0.6 rad amplitude ≈ 34°


def test_sto_holds_moments_and_forces_in_si_units() -> None:
    cols = _session_columns()
    header, labels, data = parse_opensim_storage(ex.to_sto(cols).decode())
    assert header["inDegrees"] == "no"
    got = dict(zip(labels, data.T, strict=True))
    np.testing.assert_allclose(
        got["knee_angle_l_exo_moment"],
        cols["tau_device_nm.left_knee_flexion"],
        rtol=1e-6,
        atol=1e-6,
    )
    np.testing.assert_allclose(
        got["hip_adduction_r_exo_moment"], -cols["tau_device_nm.right_hip_abduction"], atol=1e-6
    )
    np.testing.assert_allclose(got["ground_force_l_vy"], cols["grf_n.left"], rtol=1e-6)
    np.testing.assert_allclose(got["plantar_force_r_heel"], cols["plantar_n.right.heel"], rtol=1e-6)
    # the two feet share the body weight in the test loop: their sum is constant
    np.testing.assert_allclose(
        got["ground_force_l_vy"] + got["ground_force_r_vy"], 600.0, rtol=1e-6
    )


def _read_c3d(content: bytes) -> tuple[c3d.Reader, np.ndarray, np.ndarray]:
    reader = c3d.Reader(io.BytesIO(content))
    points, analog = [], []
    for _, p, a in reader.read_frames():
        points.append(p[:, :3])
        analog.append(a)
    return reader, np.stack(points), np.concatenate(analog, axis=1)


def test_c3d_opens_with_the_c3d_library_and_values_match() -> None:
    cols = _session_columns(seconds=1.234)
    reader, points, analog = _read_c3d(ex.to_c3d(cols))
    assert reader.point_rate == pytest.approx(100.0)
    assert reader.analog_rate == pytest.approx(1000.0)
    n = (cols["t_s"].size // 10) * 10  # whole point frames only
    assert reader.frame_count == n // 10 and analog.shape[1] == n
    labels = [s.strip() for s in reader.analog_labels]
    units = [s.strip() for s in reader.get("ANALOG:UNITS").string_array]
    idx = labels.index("ang.right_knee_flexion")
    assert units[idx] == "deg"
    np.testing.assert_allclose(
        analog[idx], np.degrees(cols["q_rad.right_knee_flexion"][:n]), rtol=1e-5, atol=1e-4
    )
    idx = labels.index("pl.left.met1")
    assert units[idx] == "N"
    np.testing.assert_allclose(analog[idx], cols["plantar_n.left.met1"][:n], rtol=1e-5)
    # Vicon-style angle points: x flexion, y adduction (= −abduction), sampled every 10th tick
    plabels = [s.strip() for s in reader.point_labels]
    hip = points[:, plabels.index("LHipAngles")]
    np.testing.assert_allclose(
        hip[:, 0], np.degrees(cols["q_rad.left_hip_flexion"][:n:10]), rtol=1e-5, atol=1e-4
    )
    np.testing.assert_allclose(
        hip[:, 1], -np.degrees(cols["q_rad.left_hip_abduction"][:n:10]), rtol=1e-5, atol=1e-4
    )


def test_csv_and_parquet_round_trip_every_channel() -> None:
    cols = _session_columns(seconds=0.5)
    rows = list(csv.reader(io.StringIO(ex.to_csv(cols).decode())))
    assert rows[0] == list(cols)
    assert len(rows) == 1 + cols["t_s"].size
    k = rows[0].index("q_rad.left_knee_flexion")
    np.testing.assert_allclose([float(r[k]) for r in rows[1:]], cols["q_rad.left_knee_flexion"])
    table = pq.read_table(io.BytesIO(ex.to_parquet(cols)))
    assert table.column_names == list(cols)
    np.testing.assert_allclose(
        table.column("tau_device_nm.right_knee_flexion").to_numpy(),
        cols["tau_device_nm.right_knee_flexion"],
        rtol=1e-6,  # float32 storage
        atol=1e-6,
    )
    assert table.column("mode").to_pylist()[0] == "passive"


@pytest.mark.parametrize("fmt", ex.FORMATS)
def test_researcher_exports_carry_no_identity(fmt: str) -> None:
    cols = _session_columns(seconds=0.3)
    report: Mapping[str, Any] = {"duration_s": 0.3}
    ident = ex.build_export(
        fmt, columns=cols, info=INFO, report=report, deidentified=False, salt="k"
    )
    deid = ex.build_export(fmt, columns=cols, info=INFO, report=report, deidentified=True, salt="k")
    for needle in IDENTITY:
        assert needle not in deid.content, f"{needle!r} in de-identified {fmt}"
    if fmt == "json":
        assert b"MRN-778899" in ident.content  # the therapist's export does name the patient
        body = json.loads(deid.content)
        assert body["patient"]["subject"] == ex.pseudonym(42, "k")
        assert body["patient"]["mass_kg"] == 64.0 and "patient_id" not in body["session"]
    assert ex.pseudonym(42, "k") != ex.pseudonym(42, "other-secret")


def test_bad_requests_are_clear_errors() -> None:
    with pytest.raises(ex.ExportError, match="format must be one of"):
        ex.build_export("xlsx", columns={}, info=INFO, report=None, deidentified=True, salt="k")
    with pytest.raises(ex.ExportError, match="no telemetry"):
        ex.build_export("mot", columns={}, info=INFO, report=None, deidentified=True, salt="k")
