"""Record the golden outputs: ``python -m tests.golden.record [CASE ...]`` writes
``tests/golden/data/<case>.json`` for every case of `tests.golden.cases` (or the ones named).

Each file holds the case's input, the resolved plan, the row count, the column names, a sha256
per telemetry column (of its bytes as returned: float32 round trip except ``t_s`` / ``tick``),
one sha256 of all columns together, the report as canonical JSON (and, for server sessions,
the worker's status and command outcomes); or, for a plan the product refuses, the refusal.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tests.golden import _drive
from tests.golden.cases import BY_NAME, CASES

DATA = Path(__file__).resolve().parent / "data"
RERECORD = "PYTHONPATH=$PWD python -m tests.golden.record"


def column_digest(values: np.ndarray) -> str:
    """``"<dtype> <sha256 of the bytes>"`` of one column."""
    arr = np.ascontiguousarray(values)
    return f"{arr.dtype.str} {hashlib.sha256(arr.tobytes()).hexdigest()}"


def all_columns_digest(columns: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name, values in columns.items():
        arr = np.ascontiguousarray(values)
        h.update(f"{name}\0{arr.dtype.str}\0{arr.shape}\0".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, indent=1, allow_nan=False) + "\n"


def observe(case: Mapping[str, Any]) -> dict[str, Any]:
    """Run one case now: the record its data file holds."""
    out: dict[str, Any] = {"name": case["name"], "kind": case["kind"], "sampled": case["sampled"]}
    session: dict[str, Any] | None = None
    try:
        if case["kind"] == "simulate":
            out["input"] = {"plan": case["plan"]}
            out["resolved_plan"] = _drive.resolve_plan(case["plan"])
            columns, report = _drive.simulate(case["plan"])
        else:
            out["input"] = {"seam_spec": case["seam_spec"], "commands": case["commands"]}
            out["resolved_plan"] = _drive.seam_plan(case["seam_spec"])
            columns, report, session = _drive.server_session(case["seam_spec"], case["commands"])
    except ValueError as exc:
        out["refused"] = str(exc)
        return json.loads(canonical_json(out))
    out["refused"] = None
    out["rows"] = len(columns["t_s"])
    out["columns"] = list(columns)
    out["column_sha256"] = {name: column_digest(v) for name, v in columns.items()}
    out["all_columns_sha256"] = all_columns_digest(columns)
    out["report_sha256"] = hashlib.sha256(canonical_json(report).encode()).hexdigest()
    out["report"] = report
    if session is not None:
        out["session"] = session
    return json.loads(canonical_json(out))


def path_of(name: str) -> Path:
    return DATA / f"{name}.json"


def main(argv: list[str]) -> int:
    names = argv or [c["name"] for c in CASES]
    unknown = [n for n in names if n not in BY_NAME]
    if unknown:
        print(f"unknown case(s): {', '.join(unknown)}", file=sys.stderr)
        return 2
    DATA.mkdir(parents=True, exist_ok=True)
    if not argv:  # a full record: no data file of a case that is gone
        for stale in DATA.glob("*.json"):
            if stale.stem not in BY_NAME:
                stale.unlink()
    for name in names:
        record = observe(BY_NAME[name])
        path_of(name).write_text(canonical_json(record))
        state = f"refused: {record['refused'].splitlines()[0]}" if record["refused"] else "ok"
        print(f"{name}: {state}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
