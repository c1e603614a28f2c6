"""Crash-safe telemetry store: round trip, duplicate resolution, torn files, kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from backend.services import telemetry_store as store

COLUMNS = ("t_s", "tick", "lateness_s", "mode", "fault", "q_rad.left_knee_flexion", "grf_n.left")
ROOT = Path(__file__).resolve().parents[2]


def _record(k: int) -> dict[str, object]:
    t = k * 0.001
    return {
        "t_s": t,
        "tick": k,
        "lateness_s": 1e-5 * (k % 7),
        "mode": "paused" if 400 <= k < 450 else "passive",
        "fault": "",
        "q_rad.left_knee_flexion": 0.6 * np.sin(2 * np.pi * t),
        "grf_n.left": 600.0 * (np.sin(2 * np.pi * t) > 0),
    }


def test_round_trip_through_segments_and_chunks(tmp_path: Path) -> None:
    writer = store.TelemetryWriter(
        tmp_path, COLUMNS, string_columns=("mode", "fault"), segment_rows=100, chunk_segments=4
    )
    n = 1234
    for k in range(n):
        writer.append(_record(k))
    # While running: chunks + segments are readable, in order, without duplicates.
    writer.flush()
    live = store.read_columns(tmp_path)
    np.testing.assert_array_equal(live["tick"], np.arange(n))
    assert len(store.list_files(tmp_path).parts) > 2  # chunks and segments
    text = b"".join(store.iter_csv(tmp_path, batch_rows=64)).decode()
    lines = text.splitlines()
    assert len(lines) == n + 1 and lines[0].replace('"', "").split(",") == list(COLUMNS)
    assert [line.split(",")[1] for line in lines[1:]] == [str(k) for k in range(n)]
    final = writer.close()
    assert final is not None and final.name == store.FINAL_NAME
    assert sorted(p.name for p in tmp_path.glob("*.parquet")) == [store.FINAL_NAME]
    cols = store.read_columns(tmp_path)
    np.testing.assert_array_equal(cols["tick"], np.arange(n))
    np.testing.assert_array_equal(cols["t_s"], np.arange(n) * 0.001)  # float64 kept exact
    expected = np.array([_record(k)["q_rad.left_knee_flexion"] for k in range(n)], np.float32)
    np.testing.assert_array_equal(cols["q_rad.left_knee_flexion"], expected.astype(np.float64))
    assert list(cols["mode"][398:402]) == ["passive", "passive", "paused", "paused"]
    schema = pq.read_schema(final)
    assert str(schema.field("q_rad.left_knee_flexion").type) == "float"
    meta = json.loads(schema.metadata[b"exoclinic"])
    assert meta["columns"] == list(COLUMNS) and meta["dt_s"] == 0.001
    assert pq.ParquetFile(final).metadata.num_row_groups == 1  # parts merged, not appended
    md = pq.ParquetFile(final).metadata.row_group(0).column(5)
    assert "BYTE_STREAM_SPLIT" in str(md.encodings) and md.compression == "ZSTD"


def test_on_segment_gets_each_written_segment_in_the_writer_thread(tmp_path: Path) -> None:
    """The hook for work on the telemetry outside the control loop (tracking warnings): every
    row once, in order, from the writer thread; a failing hook does not fail the telemetry."""
    import threading

    seen: list[tuple[str, np.ndarray]] = []

    def on_segment(rows: np.ndarray) -> None:
        seen.append((threading.current_thread().name, rows[:, 1].copy()))
        if len(seen) == 2:
            raise RuntimeError("a reader's bug")

    writer = store.TelemetryWriter(
        tmp_path, COLUMNS, string_columns=("mode", "fault"), segment_rows=100,
        on_segment=on_segment,
    )  # fmt: skip
    for k in range(450):
        writer.append(_record(k))
    writer.close()
    assert {name for name, _ in seen} == {"telemetry-writer"}
    np.testing.assert_array_equal(np.concatenate([r for _, r in seen]), np.arange(450))
    np.testing.assert_array_equal(store.read_columns(tmp_path)["tick"], np.arange(450))


def test_segment_buffers_are_recycled_and_come_back_zeroed(tmp_path: Path) -> None:
    """The loop thread allocates no new segment buffer once the writer keeps up: the same few
    buffers go round. A recycled buffer holds zeros, as a new one did: a record that omits a
    column stores 0 there, never the value of a tick from an earlier segment."""
    writer = store.TelemetryWriter(
        tmp_path, COLUMNS, string_columns=("mode", "fault"), segment_rows=50
    )
    seen: set[int] = set()
    n = 2000
    for k in range(n):
        rec = {**_record(k), "grf_n.left": 100.0 + k}  # never 0 while it is there
        if k >= 1000:
            del rec["grf_n.left"]  # the channel drops out half way
        writer.append(rec)
        seen.add(id(writer._numbers))
        if k % 50 == 49:
            writer.flush()  # the writer keeps up: each buffer is back before the next is taken
    writer.close()
    assert len(seen) <= store.SPARE_SEGMENT_BUFFERS + 1, len(seen)
    cols = store.read_columns(tmp_path)
    np.testing.assert_array_equal(cols["tick"], np.arange(n))
    np.testing.assert_array_equal(cols["grf_n.left"][:1000], 100.0 + np.arange(1000))
    assert np.all(cols["grf_n.left"][1000:] == 0.0)


def test_crash_between_merge_and_delete_leaves_no_duplicates(tmp_path: Path) -> None:
    writer = store.TelemetryWriter(
        tmp_path, COLUMNS, string_columns=("mode", "fault"), segment_rows=50, chunk_segments=1000
    )
    for k in range(300):
        writer.append(_record(k))
    writer.flush()
    segments = sorted(tmp_path.glob("seg-*.parquet"))
    assert len(segments) == 6
    # The writer merged segments 0..3 into a chunk and died before deleting them:
    table = store.read_table(tmp_path).slice(0, 200)
    store.write_table_atomic(tmp_path / "chunk-000000-000003.parquet", table)
    files = store.list_files(tmp_path)
    assert {p.name for p in files.stale} == {s.name for s in segments[:4]}
    np.testing.assert_array_equal(store.read_columns(tmp_path)["tick"], np.arange(300))
    result = store.recover(tmp_path)
    assert result.ticks == 300 and result.telemetry_files == [store.FINAL_NAME]
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".parquet") == [
        store.FINAL_NAME
    ]


def test_recovery_drops_torn_files_and_keeps_every_file_readable(tmp_path: Path) -> None:
    writer = store.TelemetryWriter(
        tmp_path, COLUMNS, string_columns=("mode", "fault"), segment_rows=100
    )
    for k in range(250):
        writer.append(_record(k))
    writer.flush()
    # What a kill -9 in the middle of a write leaves: a half-written temporary file.
    good = sorted(tmp_path.glob("seg-*.parquet"))[-1].read_bytes()
    (tmp_path / "seg-000003.parquet.tmp").write_bytes(good[: len(good) // 2])
    result = store.recover(tmp_path)
    assert result.removed_temporary == 1 and result.ticks == 250
    assert result.last_t_s == pytest.approx(0.249)
    for path in tmp_path.glob("*.parquet"):
        pq.read_metadata(path)


def test_a_failing_disk_is_reported_to_the_loop(tmp_path: Path) -> None:
    directory = tmp_path / "s"
    writer = store.TelemetryWriter(
        directory, COLUMNS, string_columns=("mode", "fault"), segment_rows=10
    )
    for path in directory.iterdir():
        path.unlink()
    directory.rmdir()  # the writer thread's next write fails
    with pytest.raises(store.TelemetryError):
        for k in range(1000):
            writer.append(_record(k))
            time.sleep(0.0005 if k % 10 == 9 else 0)
    with pytest.raises(ValueError, match="duplicate"):
        store.TelemetryWriter(tmp_path / "x", ("t_s", "t_s"))


_WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from backend.services.telemetry_store import TelemetryWriter
    cols = ["t_s", "tick", "mode"] + [f"q_rad.j{i}" for i in range(40)]
    w = TelemetryWriter(sys.argv[1], cols, string_columns=["mode"])
    t0 = w.meta["t0_monotonic_s"]
    print("ready", flush=True)
    k = 0
    while True:
        due = t0 + k * 0.001
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        rec = {"t_s": k * 0.001, "tick": k, "mode": "passive"}
        rec.update({f"q_rad.j{i}": np.sin(k * 0.001 + i) for i in range(40)})
        w.append(rec)
        k += 1
    """
)


def test_kill_9_of_the_writing_process_loses_at_most_the_last_second(tmp_path: Path) -> None:
    with subprocess.Popen(
        [sys.executable, "-c", _WRITER_SCRIPT, str(tmp_path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ) as proc:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"
        time.sleep(2.5)
        killed_at = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    t0 = store.read_meta(tmp_path)["t0_monotonic_s"]
    # Every file under its final name is readable, before any recovery.
    files = store.list_files(tmp_path)
    for path in files.readable:
        pq.read_metadata(path)
    result = store.recover(tmp_path)
    assert result.last_t_s is not None
    lost_s = (killed_at - t0) - result.last_t_s
    assert lost_s <= 1.0, f"lost {lost_s:.3f} s of telemetry"
    cols = store.read_columns(tmp_path)
    np.testing.assert_array_equal(cols["tick"], np.arange(cols["tick"].size))


def test_a_simulated_session_takes_at_most_60_percent_of_raw_float32(tmp_path: Path) -> None:
    """The MuJoCo patient + exoskeleton under the therapy loop (sensor noise on), headless;
    measured on the ticks where the therapy ran (not the quiet tail after a stop)."""
    from backend.services.runner import therapy_loop_factory

    spec = {
        "session_id": 1,
        "device": "full-7dof",
        "mode": "passive",
        "trajectory": "gait",
        "duration_s": 3.0,
        # full-7dof's walking default on the treadmill (its normative gait there is refused)
        "parameters": {"scenario": "treadmill", "speed": "VerySlow", "belt_adapted": True},
        "patient": {"height_m": 1.75, "mass_kg": 72.0, "affected_side": "right"},
        "telemetry_dir": str(tmp_path),
    }
    loop, device = therapy_loop_factory(spec, "sim")
    rows: list[np.ndarray] = []
    with device:  # __enter__ starts it
        while not loop.finished and len(rows) < 2000:
            row = np.asarray(loop.step(0.0))
            if loop.label("mode", row[3]) != "passive":  # stopping / e-stop: not therapy
                break
            rows.append(row.copy())
    assert len(rows) >= 500, f"the simulated therapy ran only {len(rows)} ticks"
    data = np.array(rows)
    writer = store.TelemetryWriter(tmp_path / "t", loop.columns)
    for row in data:
        writer.append_row(row)
    writer.close()
    raw = store.raw_float32_bytes(*data.shape)
    ratio = store.disk_bytes(tmp_path / "t") / raw
    assert ratio <= 0.60, f"telemetry on disk is {ratio:.0%} of raw float32"
    # and it is lossless at float32: what comes back is the float32 of what went in
    cols = store.read_columns(tmp_path / "t")
    k = loop.columns.index("q_rad.right_knee_flexion")
    np.testing.assert_array_equal(cols["q_rad.right_knee_flexion"], data[:, k].astype(np.float32))
    assert np.ptp(data[:, k]) > 0.05  # the knee moved: this is not a constant signal
