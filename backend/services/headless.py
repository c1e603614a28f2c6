"""Headless sessions: a plan run through the one session engine as fast as it goes, and the
files it leaves (``telemetry.parquet``, the report).

What ``exo simulate``, ``exo batch`` and the simulations API share: `run_plan` (plan →
telemetry columns as stored + report) and `write_parquet`. The same plan and seed give
byte-identical telemetry and reports; wall-clock figures are kept apart (`split_wall_clock`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from therapy.engine import HeadlessRun
    from therapy.plan import SessionPlan
    from therapy.telemetry import Telemetry

#: Columns stored in full precision (the rest as float32).
_FLOAT32_EXEMPT = ("t_s", "tick")

#: Keys of `HeadlessRun.summary()` that measure the machine, not the session: they go to
#: ``run.json``, not into the report (same plan and seed → byte-identical report.json).
WALL_CLOCK_KEYS: tuple[str, ...] = ("wall_s", "real_time_factor")


def split_wall_clock(summary: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the run summary without wall-clock figures, the wall-clock figures)."""
    run = {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}
    wall = {k: summary[k] for k in WALL_CLOCK_KEYS if k in summary}
    return run, wall


def normalise_plan(plan: Mapping[str, Any]) -> SessionPlan:
    """Validate a plan dict (ValueError naming the field) → the resolved `SessionPlan`."""
    from therapy.plan import SessionPlan

    return SessionPlan.from_dict(plan)


def make_device(plan: SessionPlan, backend: str = "sim") -> Any:
    """The exoskeleton for a plan: simulated, or the CANopen driver against emulated drives."""
    from backend.services.device_factory import make_session_device

    return make_session_device(plan, backend)


def stored_columns(telemetry: Telemetry) -> dict[str, np.ndarray]:
    """The telemetry columns as stored: float32 round trip except t_s / tick.

    The round trip is done in place, through one float32 buffer, in the columns
    ``as_columns`` has just made for this call (two new arrays per column took ~45 % longer)."""
    import numpy as np

    cols = telemetry.as_columns()
    out: dict[str, np.ndarray] = {}
    buffer: np.ndarray | None = None
    for name, values in cols.items():
        if name not in _FLOAT32_EXEMPT and name not in ("mode", "fault"):
            if buffer is None or buffer.shape != values.shape:
                buffer = np.empty(values.shape, dtype=np.float32)
            np.copyto(buffer, values, casting="same_kind")
            np.copyto(values, buffer)
        out[name] = values
    return out


def run_plan(
    plan: Mapping[str, Any] | SessionPlan,
    *,
    progress: Callable[[float], None] | None = None,
    device: Any = None,
    check_feasibility: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, Any], HeadlessRun]:
    """Run a plan headless: (columns as stored, report, run).
    ``check_feasibility``: `therapy.feasibility` refuses a plan known to fault (ValueError);
    off only to watch such a plan fault.

    The report holds no wall-clock figures (they are in ``run.wall_s``)."""
    from therapy.devices import load_device
    from therapy.engine import compile_session, run_headless
    from therapy.plan import SessionPlan
    from therapy.report import session_report_for

    spec = plan if isinstance(plan, SessionPlan) else normalise_plan(plan)
    profile = load_device(spec.device)
    exo = device if device is not None else make_device(spec)
    try:
        engine = compile_session(spec, exo, profile=profile, check_feasibility=check_feasibility)
    except BaseException:
        exo.close()
        raise
    total = spec.duration_s

    def on_rows(rows: np.ndarray) -> None:
        if progress is not None and rows.size:
            progress(min(float(rows[-1, 0]) / total, 1.0))

    result = run_headless(
        engine,
        on_rows=on_rows if progress else None,
        chunk_rows=500 if progress else None,
    )
    columns = stored_columns(result.telemetry)
    report = session_report_for(
        spec, columns, estop_at_s=result.estop_requested_at_s, profile=profile
    )
    report["run"], _wall = split_wall_clock(result.summary())
    return columns, report, result


#: Columns stored dictionary-encoded (names, a handful of distinct values). The numeric columns
#: are not: with pyarrow's default (a dictionary tried for every column) almost every float
#: column overflows its dictionary page and falls back to plain, and writing took ~2.7× as
#: long for a ~1.4× larger file (full-7dof, 20 s: 61 ms / 6.4 MB vs 23 ms / 4.6 MB).
DICTIONARY_COLUMNS: tuple[str, ...] = ("mode", "fault")


def _label_array(values: np.ndarray, label_of: Callable[[Any], str]) -> Any:
    """Codes → a dictionary array of their names, value for value the array
    ``pa.array([label_of(v) for v in values]).dictionary_encode()`` (dictionary in order of
    first appearance), with ``label_of`` called once per distinct code, not once per row."""
    import numpy as np
    import pyarrow as pa

    codes, first, inverse = np.unique(np.asarray(values), return_index=True, return_inverse=True)
    labels = [label_of(v) for v in codes]
    first_row: dict[str, int] = {}
    for label, row in zip(labels, first.tolist(), strict=True):
        first_row[label] = min(first_row.get(label, row), row)
    dictionary = sorted(first_row, key=first_row.__getitem__)
    index_of = {label: i for i, label in enumerate(dictionary)}
    to_index = np.array([index_of[label] for label in labels], dtype=np.int32)
    return pa.DictionaryArray.from_arrays(
        pa.array(to_index[inverse.reshape(-1)], type=pa.int32()),
        pa.array(dictionary, type=pa.string()),
    )


def _mode_label(code: Any) -> str:
    from therapy.codes import MODE_NAMES

    return MODE_NAMES.get(int(code), str(code))


def _fault_label(code: Any) -> str:
    from therapy.telemetry import FAULT_NAMES

    return FAULT_NAMES.get(int(code), "") if code else ""


def write_parquet(path: Path, columns: Mapping[str, np.ndarray]) -> None:
    """The columns → ``telemetry.parquet``: ``t_s`` float64, ``tick`` int64, ``mode`` /
    ``fault`` as names (dictionary-encoded), the rest float32."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays: dict[str, Any] = {}
    for name, values in columns.items():
        if name == "t_s":
            arrays[name] = pa.array(values, type=pa.float64())
        elif name == "tick":
            arrays[name] = pa.array(values.astype(np.int64))
        elif name == "mode":
            arrays[name] = _label_array(values, _mode_label)
        elif name == "fault":
            arrays[name] = _label_array(values, _fault_label)
        else:
            arrays[name] = pa.array(values.astype(np.float32))
    dictionary = [n for n in DICTIONARY_COLUMNS if n in arrays]
    pq.write_table(pa.table(arrays), path, use_dictionary=dictionary)
