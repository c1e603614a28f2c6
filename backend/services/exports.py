"""Session exports: CSV, Parquet, OpenSim ``.mot`` / ``.sto``, C3D and the report as JSON.

Pure functions of plain data: ``columns`` (telemetry column → numpy array, as
``telemetry_store.read_columns`` returns), a ``SessionInfo`` mapping (session, patient, plan,
events) and the report. The API route reads the rows, the telemetry and writes the audit row.

OpenSim names and signs follow the Rajagopal et al. (2016) full-body model (also the
gait2392 names except that there ``knee_angle`` is negative in flexion):

========================  ======================  ====
ExoClinic joint           OpenSim coordinate      sign
========================  ======================  ====
hip_flexion               hip_flexion_<r|l>       +1
hip_abduction             hip_adduction_<r|l>     -1
hip_rotation              hip_rotation_<r|l>      +1  (internal rotation positive)
knee_flexion              knee_angle_<r|l>        +1
ankle_dorsiflexion        ankle_angle_<r|l>       +1
ankle_pronation           subtalar_angle_<r|l>    -1  (subtalar positive = inversion)
========================  ======================  ====

``knee_displacement`` and ``shank_rotation`` have no coordinate in those models; they are in the
CSV / Parquet / C3D exports only.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from numpy.typing import NDArray

from backend.services.telemetry_store import write_options

ExportFormat = Literal["csv", "parquet", "mot", "sto", "c3d", "json"]
FORMATS: tuple[str, ...] = ("csv", "parquet", "mot", "sto", "c3d", "json")
MEDIA_TYPES: dict[str, str] = {
    "csv": "text/csv",
    "parquet": "application/vnd.apache.parquet",
    "mot": "text/plain",
    "sto": "text/plain",
    "c3d": "application/octet-stream",
    "json": "application/json",
}
#: ExoClinic joint (one leg) → (OpenSim coordinate stem, sign).
OPENSIM_COORDINATES: dict[str, tuple[str, float]] = {
    "hip_flexion": ("hip_flexion", 1.0),
    "hip_abduction": ("hip_adduction", -1.0),
    "hip_rotation": ("hip_rotation", 1.0),
    "knee_flexion": ("knee_angle", 1.0),
    "ankle_dorsiflexion": ("ankle_angle", 1.0),
    "ankle_pronation": ("subtalar_angle", -1.0),
}
#: Patient fields that identify a person; never in a researcher's export.
IDENTIFYING_FIELDS: frozenset[str] = frozenset(
    {"first_name", "last_name", "name", "full_name", "mrn", "birth_date", "notes", "email"}
)
Columns = Mapping[str, NDArray[Any]]


class ExportError(ValueError):
    """The export cannot be built (unknown format, no telemetry...)."""


@dataclass(frozen=True)
class ExportFile:
    """One export, ready to send."""

    filename: str
    media_type: str
    content: bytes


# -- helpers ----------------------------------------------------------------------------------
def split_joint(joint: str) -> tuple[str, str]:
    """``"left_knee_flexion"`` → ``("left", "knee_flexion")``."""
    side, _, name = joint.partition("_")
    if side not in ("left", "right") or not name:
        raise ExportError(f"joint name {joint!r} does not start with left_/right_")
    return side, name


def device_joints(columns: Columns) -> list[str]:
    """Device joint names present in the telemetry, in column order."""
    return [c.split(".", 1)[1] for c in columns if c.startswith("q_rad.")]


def _time(columns: Columns) -> NDArray[np.float64]:
    if "t_s" not in columns:
        raise ExportError("telemetry has no t_s column")
    return np.asarray(columns["t_s"], dtype=np.float64)


def pseudonym(patient_id: Any, salt: str) -> str:
    """Stable subject code for de-identified exports (same patient → same code)."""
    digest = hashlib.sha256(f"{salt}:{patient_id}".encode()).hexdigest()
    return f"S{digest[:10]}"


def deidentify(info: Mapping[str, Any], *, salt: str) -> dict[str, Any]:
    """Copy of ``info`` without names, MRN, birth date or free text; patient id → pseudonym."""
    out = dict(info)
    patient = dict(out.get("patient") or {})
    pid = patient.pop("id", None)
    for key in IDENTIFYING_FIELDS:
        patient.pop(key, None)
    patient["subject"] = pseudonym(pid, salt)
    out["patient"] = patient
    session = dict(out.get("session") or {})
    for key in ("patient_id", "notes"):
        session.pop(key, None)
    out["session"] = session
    return out


def subject_label(info: Mapping[str, Any]) -> str:
    """Label used inside files: the pseudonym when de-identified, else the session id."""
    patient = info.get("patient") or {}
    if "subject" in patient:
        return str(patient["subject"])
    return f"session{(info.get('session') or {}).get('id', '')}"


def _safe_name(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in text)[:60]


# -- formats ----------------------------------------------------------------------------------
def to_csv(columns: Columns) -> bytes:
    """Every telemetry column, one row per tick, header = column names."""
    table = pa.table({name: np.asarray(values) for name, values in columns.items()})
    sink = io.BytesIO()
    pacsv.write_csv(table, sink)
    return sink.getvalue()


def to_parquet(columns: Columns, meta: Mapping[str, Any] | None = None) -> bytes:
    """Every telemetry column (float32 / BYTE_STREAM_SPLIT / zstd like the store)."""

    arrays: dict[str, pa.Array] = {}
    for name, values in columns.items():
        arr = np.asarray(values)
        if arr.dtype == object or arr.dtype.kind in "US":
            arrays[name] = pa.array([str(v) for v in arr], pa.string()).dictionary_encode()
        elif name == "tick":
            arrays[name] = pa.array(arr.astype(np.int64))
        elif name == "t_s":
            arrays[name] = pa.array(arr.astype(np.float64))
        else:
            arrays[name] = pa.array(arr.astype(np.float32))
    table = pa.table(arrays)
    if meta:
        table = table.replace_schema_metadata({"exoclinic": json.dumps(meta, default=str)})
    sink = io.BytesIO()
    pq.write_table(table, sink, **write_options(table.schema))
    return sink.getvalue()


def _storage_text(
    name: str,
    labels: Sequence[str],
    data: NDArray[np.float64],
    *,
    in_degrees: bool,
    comments: Sequence[str] = (),
) -> bytes:
    """OpenSim Storage (version 1): name, key=value lines, endheader, labels, tab rows."""
    if data.shape[1] != len(labels):
        raise ExportError("internal: labels and data disagree")
    lines = [
        name,
        "version=1",
        f"nRows={data.shape[0]}",
        f"nColumns={data.shape[1]}",
        f"inDegrees={'yes' if in_degrees else 'no'}",
    ]
    lines += [c for c in comments if "\n" not in c and "=" not in c.split(" ", 1)[0]]
    lines.append("endheader")
    lines.append("\t".join(labels))
    buf = io.StringIO()
    buf.write("\n".join(lines) + "\n")
    np.savetxt(buf, data, fmt="%.8g", delimiter="\t")
    return buf.getvalue().encode()


def opensim_coordinates(columns: Columns) -> list[tuple[str, str, float]]:
    """``(device joint, OpenSim coordinate, sign)`` for the joints OpenSim models have."""
    out = []
    for joint in device_joints(columns):
        side, name = split_joint(joint)
        if name in OPENSIM_COORDINATES:
            stem, sign = OPENSIM_COORDINATES[name]
            out.append((joint, f"{stem}_{side[0]}", sign))
    return out


def to_mot(columns: Columns, *, name: str = "exoclinic_kinematics") -> bytes:
    """OpenSim motion: time + joint angles in degrees (``inDegrees=yes``)."""
    t = _time(columns)
    coords = opensim_coordinates(columns)
    if not coords:
        raise ExportError("telemetry has no joint that maps to an OpenSim coordinate")
    data = np.empty((t.size, 1 + len(coords)))
    data[:, 0] = t
    for i, (joint, _, sign) in enumerate(coords):
        data[:, 1 + i] = sign * np.degrees(np.asarray(columns[f"q_rad.{joint}"], np.float64))
    labels = ["time"] + [c for _, c, _ in coords]
    return _storage_text(
        name,
        labels,
        data,
        in_degrees=True,
        comments=["# ExoClinic joint angles, Rajagopal 2016 names"],
    )


def sto_labels_and_data(columns: Columns) -> tuple[list[str], NDArray[np.float64]]:
    """Torques (OpenSim ``<coordinate>_moment`` style), GRF, CoP, plantar and harness forces."""
    t = _time(columns)
    labels = ["time"]
    series: list[NDArray[np.float64]] = [t]
    for joint, coord, sign in opensim_coordinates(columns):
        for prefix, tag in (
            ("tau_device_nm", "exo_moment"),
            ("tau_patient_nm", "patient_moment"),
            ("tau_interaction_nm", "interaction_moment"),
        ):
            key = f"{prefix}.{joint}"
            if key in columns:
                labels.append(f"{coord}_{tag}")
                series.append(sign * np.asarray(columns[key], np.float64))
    for side in ("left", "right"):
        s = side[0]
        # OpenSim ground: x forward, y up, z right; CoP is in the foot frame (x toes, y left).
        for key, label, sign in (
            (f"grf_n.{side}", f"ground_force_{s}_vy", 1.0),
            (f"cop_m.{side}.x", f"ground_force_{s}_px", 1.0),
            (f"cop_m.{side}.y", f"ground_force_{s}_pz", -1.0),
        ):
            if key in columns:
                labels.append(label)
                series.append(sign * np.asarray(columns[key], np.float64))
        for key in columns:
            if key.startswith(f"plantar_n.{side}."):
                labels.append(f"plantar_force_{s}_{key.rsplit('.', 1)[1]}")
                series.append(np.asarray(columns[key], np.float64))
    if "harness_n" in columns:
        labels.append("harness_force")
        series.append(np.asarray(columns["harness_n"], np.float64))
    return labels, np.column_stack(series)


def to_sto(columns: Columns, *, name: str = "exoclinic_kinetics") -> bytes:
    """OpenSim storage of torques (N·m) and forces (N), CoP (m); ``inDegrees=no``."""
    labels, data = sto_labels_and_data(columns)
    if len(labels) == 1:
        raise ExportError("telemetry has no torque or force column")
    return _storage_text(
        name,
        labels,
        data,
        in_degrees=False,
        comments=["# moments N*m about the coordinates; forces N; CoP m in the foot frame"],
    )


#: C3D analog channel groups: telemetry prefix → (label prefix, unit, scale).
_C3D_ANALOG: tuple[tuple[str, str, str, float], ...] = (
    ("q_rad.", "ang.", "deg", 180.0 / math.pi),
    ("tau_device_nm.", "taudev.", "Nm", 1.0),
    ("tau_patient_nm.", "taupat.", "Nm", 1.0),
    ("tau_interaction_nm.", "tauint.", "Nm", 1.0),
    ("plantar_n.", "pl.", "N", 1.0),
    ("grf_n.", "grf.", "N", 1.0),
    ("cop_m.", "cop.", "m", 1.0),
    ("harness_n", "harness", "N", 1.0),
)
#: Vicon-style angle points: (label suffix, (x, y, z) joint names and signs).
_C3D_ANGLE_POINTS: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = (
    ("HipAngles", (("hip_flexion", 1.0), ("hip_abduction", -1.0), ("hip_rotation", 1.0))),
    ("KneeAngles", (("knee_flexion", 1.0), ("", 0.0), ("shank_rotation", 1.0))),
    ("AnkleAngles", (("ankle_dorsiflexion", 1.0), ("ankle_pronation", -1.0), ("", 0.0))),
)


def c3d_analog_channels(columns: Columns) -> list[tuple[str, str, str, NDArray[np.float64]]]:
    """``(label, unit, telemetry column, values in unit)`` of every C3D analog channel."""
    out = []
    for prefix, label_prefix, unit, scale in _C3D_ANALOG:
        for key in columns:
            if key == prefix or (prefix.endswith(".") and key.startswith(prefix)):
                label = label_prefix + key[len(prefix) :]
                out.append((label[:32], unit, key, scale * np.asarray(columns[key], np.float64)))
    return out


def c3d_angle_points(columns: Columns) -> list[tuple[str, NDArray[np.float64]]]:
    """``(label, (T, 3) degrees)`` Vicon-style angle points (e.g. ``LKneeAngles``)."""
    joints = set(device_joints(columns))
    n = _time(columns).size
    out = []
    for side in ("left", "right"):
        for suffix, axes in _C3D_ANGLE_POINTS:
            if f"{side}_{axes[0][0]}" not in joints:
                continue
            xyz = np.zeros((n, 3))
            for i, (name, sign) in enumerate(axes):
                if name and f"{side}_{name}" in joints:
                    xyz[:, i] = sign * np.degrees(columns[f"q_rad.{side}_{name}"])
            out.append((side[0].upper() + suffix, xyz))
    return out


def to_c3d(columns: Columns, *, analog_per_frame: int = 10, subject: str = "") -> bytes:
    """C3D: every channel as an analog channel at the control rate; angle points at
    1/``analog_per_frame`` of it. Trailing ticks that do not fill a point frame are left out."""
    import c3d

    t = _time(columns)
    if t.size < 2:
        raise ExportError("too few telemetry rows for a C3D file")
    fs_hz = round(1.0 / float(np.median(np.diff(t))))
    if fs_hz % analog_per_frame:
        analog_per_frame = 1
    frames = t.size // analog_per_frame
    if frames == 0:
        raise ExportError("too few telemetry rows for a C3D file")
    analog = c3d_analog_channels(columns)
    points = c3d_angle_points(columns)
    if not points:
        raise ExportError("telemetry has no joint angle for C3D points")
    writer = c3d.Writer(
        point_rate=fs_hz / analog_per_frame,
        analog_rate=fs_hz,
        point_scale=-1.0,
        point_units="deg ",
    )
    writer.set_point_labels([label for label, _ in points])
    writer.set_analog_labels([label for label, *_ in analog])
    writer.analog_group.add_str(
        "UNITS", "Analog units", *_packed([unit for _, unit, _, _ in analog])
    )
    writer.analog_group.add_str(
        "DESCRIPTIONS", "Telemetry column", *_packed([key for _, _, key, _ in analog])
    )
    writer.point_group.add_str("DESCRIPTIONS", "Angles (deg)", *_packed([p for p, _ in points]))
    if subject:
        writer.add_group(20, "SUBJECTS", "Subject")
        writer.get("SUBJECTS").add_str("NAMES", "Subject", *_packed([subject]))
    used = frames * analog_per_frame
    analog_block = np.stack([v[:used] for *_, v in analog]).astype(np.float32)
    point_block = np.stack([xyz[:used:analog_per_frame] for _, xyz in points]).astype(np.float32)
    frame_list = []
    for f in range(frames):
        pts = np.zeros((len(points), 5), np.float32)
        pts[:, :3] = point_block[:, f]
        a = analog_block[:, f * analog_per_frame : (f + 1) * analog_per_frame]
        frame_list.append((pts, a))
    writer.add_frames(frame_list)
    sink = io.BytesIO()
    writer.write(sink)
    return sink.getvalue()


def _packed(labels: Sequence[str]) -> tuple[str, int, int]:
    width = max(1, max(len(s) for s in labels))
    return "".join(s.ljust(width) for s in labels), width, len(labels)


def to_json(info: Mapping[str, Any], report: Mapping[str, Any] | None) -> bytes:
    """The session record (as given, de-identified or not) with its report."""
    body = dict(info)
    body["report"] = report
    return json.dumps(body, indent=1, default=str, allow_nan=False).encode()


def build_export(
    fmt: str,
    *,
    columns: Columns | None,
    info: Mapping[str, Any],
    report: Mapping[str, Any] | None,
    deidentified: bool,
    salt: str,
) -> ExportFile:
    """One export of a session. ``info`` has ``session``, ``patient`` (and may have ``plan``,
    ``events``); with ``deidentified`` the patient's identity is removed from every format."""
    if fmt not in FORMATS:
        raise ExportError(f"format must be one of {', '.join(FORMATS)}; got {fmt!r}")
    if deidentified:
        info = deidentify(info, salt=salt)
    session_id = (info.get("session") or {}).get("id", "x")
    label = _safe_name(subject_label(info))
    stem = f"session-{session_id}"
    if fmt == "json":
        content = to_json(info, report)
    else:
        if columns is None or not len(columns) or _time(columns).size == 0:
            raise ExportError("this session has no telemetry to export")
        if fmt == "csv":
            content = to_csv(columns)
        elif fmt == "parquet":
            content = to_parquet(columns, {"session_id": session_id, "subject": label})
        elif fmt == "mot":
            content = to_mot(columns, name=f"{stem}_{label}_kinematics")
        elif fmt == "sto":
            content = to_sto(columns, name=f"{stem}_{label}_kinetics")
        else:
            content = to_c3d(columns, subject=label)
    return ExportFile(f"{stem}.{fmt}", MEDIA_TYPES[fmt], content)
