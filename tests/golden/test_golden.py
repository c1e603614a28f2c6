"""Sessions run today as they were recorded in ``tests/golden/data``: the same plans, seeds and
commands give the same telemetry (per-column sha256) and the same reports.

The default run checks the cases marked ``sampled`` (every device, every mode, every server
session, every non-default option); ``EXO_GOLDEN_ALL=1`` checks all of them.
"""

from __future__ import annotations

import json
import os
from typing import Any

import pytest

from tests.golden.cases import CASES
from tests.golden.record import RERECORD, observe, path_of

RUN_ALL = os.environ.get("EXO_GOLDEN_ALL") == "1"
SELECTED = [c for c in CASES if RUN_ALL or c["sampled"]]


def _first_difference(want: Any, got: Any, where: str) -> str | None:
    """The path of the first place two JSON values differ, with both values there."""
    if isinstance(want, dict) and isinstance(got, dict):
        for key in sorted(set(want) | set(got)):
            if key not in got:
                return f"{where}.{key}: missing now (recorded {json.dumps(want[key])[:200]})"
            if key not in want:
                return f"{where}.{key}: new (now {json.dumps(got[key])[:200]})"
            found = _first_difference(want[key], got[key], f"{where}.{key}")
            if found:
                return found
        return None
    if isinstance(want, list) and isinstance(got, list):
        for i, (w, g) in enumerate(zip(want, got, strict=False)):
            found = _first_difference(w, g, f"{where}[{i}]")
            if found:
                return found
        if len(want) != len(got):
            return f"{where}: {len(want)} items recorded, {len(got)} now"
        return None
    if want != got or type(want) is not type(got):
        return f"{where}: recorded {json.dumps(want)[:200]}, now {json.dumps(got)[:200]}"
    return None


def _mismatch(want: dict[str, Any], got: dict[str, Any]) -> str | None:
    """What differs first, in the order that says most: refusal, columns, report, the rest."""
    if want.get("refused") != got.get("refused"):
        return _first_difference(want.get("refused"), got.get("refused"), "refused")
    if want.get("columns") != got.get("columns"):
        return _first_difference(want.get("columns"), got.get("columns"), "columns")
    if want.get("rows") != got.get("rows"):
        return f"rows: recorded {want.get('rows')}, now {got.get('rows')}"
    for name in want.get("columns") or ():
        if want["column_sha256"][name] != got["column_sha256"][name]:
            return f"telemetry column {name!r}: sha256 differs ({want['column_sha256'][name]} recorded, {got['column_sha256'][name]} now)"
    for key in ("report", "session", "resolved_plan", "input"):
        found = _first_difference(want.get(key), got.get(key), key)
        if found:
            return found
    return _first_difference(want, got, "record")


@pytest.mark.parametrize("case", SELECTED, ids=[c["name"] for c in SELECTED])
def test_session_output_is_as_recorded(case: dict[str, Any]) -> None:
    path = path_of(case["name"])
    assert path.exists(), f"no golden record {path.name}; record it: {RERECORD} {case['name']}"
    want = json.loads(path.read_text())
    got = observe(case)
    diff = _mismatch(want, got)
    assert diff is None, (
        f"golden case {case['name']}: {diff}\n"
        f"if this change of behaviour is intended, re-record: {RERECORD} {case['name']}"
    )


def test_every_case_has_a_record_and_every_record_a_case() -> None:
    names = {c["name"] for c in CASES}
    recorded = {p.stem for p in path_of("x").parent.glob("*.json")}
    assert recorded == names, (
        f"missing: {sorted(names - recorded)}, stale: {sorted(recorded - names)}; "
        f"re-record: {RERECORD}"
    )


def test_the_sample_covers_every_device_mode_and_server_session() -> None:
    sampled = [c for c in CASES if c["sampled"]]
    sims = [c["plan"] for c in sampled if c["kind"] == "simulate"]
    from tests.golden.cases import DEVICES, MODES

    assert {p["device"] for p in sims} >= set(DEVICES)
    assert {p["mode"] for p in sims} >= set(MODES)
    assert all(c["sampled"] for c in CASES if c["kind"] == "server_session")
