"""Readers vs. the writer's compaction: a read of a session's telemetry during or right after
the end (segments merged into ``telemetry.parquet``, the parts deleted) never fails with a
vanished file and returns every row written (the export 500 seen under load)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import update

from backend.db.models import TherapySession
from backend.services import telemetry_store as store
from tests.backend.conftest import ApiFactory, patient_body
from tests.backend.test_telemetry import COLUMNS, _record

V1 = "/api/v1"


def _write_parts(directory: Path, n: int, *, segment_rows: int = 50) -> store.TelemetryWriter:
    """``n`` rows as chunks + segments, the writer left open (not yet finalised)."""
    writer = store.TelemetryWriter(
        directory,
        COLUMNS,
        string_columns=("mode", "fault"),
        segment_rows=segment_rows,
        chunk_segments=4,
    )
    for k in range(n):
        writer.append(_record(k))
    writer.flush()
    return writer


def _compact_after_listing(
    monkeypatch: pytest.MonkeyPatch, directory: Path, *, skip: int = 0
) -> list[int]:
    """Run the end-of-session compaction right after a reader's listing (the ``skip`` first
    listings are left alone): the reader then opens files that were just deleted."""
    original = store.list_files
    calls = [0]
    done = [False]

    def listing_then_compaction(d: Path) -> store.TelemetryFiles:
        files = original(d)
        calls[0] += 1
        if calls[0] > skip and not done[0] and Path(d) == directory and files.final is None:
            done[0] = True
            monkeypatch.setattr(store, "list_files", original)  # finalize lists, too
            store.finalize(directory)
            monkeypatch.setattr(store, "list_files", listing_then_compaction)
        return files

    monkeypatch.setattr(store, "list_files", listing_then_compaction)
    return calls


@pytest.mark.parametrize(
    "read",
    [
        lambda d: store.read_columns(d)["tick"],
        lambda d: np.array(
            [int(line.split(b",")[1]) for line in b"".join(store.iter_csv(d)).splitlines()[1:]]
        ),
    ],
    ids=["read_columns", "iter_csv"],
)
def test_a_read_racing_the_final_compaction_is_complete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, read: Callable[[Path], Any]
) -> None:
    n = 1234
    writer = _write_parts(tmp_path, n)
    assert store.list_files(tmp_path).final is None and len(store.list_files(tmp_path).parts) > 3
    _compact_after_listing(monkeypatch, tmp_path)
    ticks = read(tmp_path)
    # The compaction did run between the listing and the open, and deleted the parts.
    assert sorted(p.name for p in tmp_path.glob("*.parquet")) == [store.FINAL_NAME]
    np.testing.assert_array_equal(ticks, np.arange(n))
    writer.close()


def test_disk_bytes_racing_the_final_compaction(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writer = _write_parts(tmp_path, 700)
    _compact_after_listing(monkeypatch, tmp_path)
    size = store.disk_bytes(tmp_path)
    assert size == (tmp_path / store.FINAL_NAME).stat().st_size
    writer.close()


def test_readers_hammering_a_session_that_ends_never_fail_and_see_a_prefix(
    tmp_path: Path,
) -> None:
    """Real threads: the writer writes segments, merges chunks and finalises while readers
    read in a loop; every read is the rows 0..k-1 in order, the last one all of them."""
    n = 6000
    writer = store.TelemetryWriter(
        tmp_path, COLUMNS, string_columns=("mode", "fault"), segment_rows=20, chunk_segments=5
    )
    errors: list[BaseException] = []
    lengths: list[int] = []
    stop = threading.Event()

    def reader(kind: str) -> None:
        while not stop.is_set():
            try:
                if kind == "columns":
                    ticks = store.read_columns(tmp_path)["tick"]
                else:
                    lines = b"".join(store.iter_csv(tmp_path, batch_rows=97)).splitlines()[1:]
                    ticks = np.array([int(line.split(b",")[1]) for line in lines])
                np.testing.assert_array_equal(ticks, np.arange(len(ticks)))
                lengths.append(len(ticks))
            except BaseException as exc:
                errors.append(exc)
                return

    threads = [threading.Thread(target=reader, args=(k,)) for k in ("columns", "csv", "columns")]
    for t in threads:
        t.start()
    try:
        for k in range(n):
            writer.append(_record(k))
            if k % 500 == 0:
                writer.flush(wait=False)
        writer.close()
        for _ in range(20):  # reads after the end, too
            if errors:
                break
            np.testing.assert_array_equal(store.read_columns(tmp_path)["tick"], np.arange(n))
    finally:
        stop.set()
        for t in threads:
            t.join(60)
    assert not errors, errors[0]
    assert lengths and max(lengths) == n


def test_export_right_after_the_end_is_complete_not_a_500(
    make_api: ApiFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The route: the session is over, the worker compacts while the export reads."""
    api = make_api()
    pid = api.post(f"{V1}/patients", "ther1", json=patient_body()).json()["id"]
    sid = api.post(
        f"{V1}/sessions",
        "ther1",
        json={"patient_id": pid, "device": "treadmill-3dof", "mode": "passive",
              "trajectory": "gait", "duration_s": 60,
              # the device's default gait (a passive Free normative gait is refused, 422)
              "parameters": {"speed": "VerySlow", "belt_adapted": True}},
    ).json()["id"]  # fmt: skip
    directory = api.app.state.settings.data_dir / "sessions" / str(sid)
    n = 900
    for fmt in ("parquet", "csv", "mot"):
        for p in directory.glob("*"):
            p.unlink()
        writer = _write_parts(directory, n)
        with api.app.state.db.session() as db:
            db.execute(
                update(TherapySession)
                .where(TherapySession.id == sid)
                .values(status="stopped", telemetry_dir=str(directory))
            )
        # The route lists once itself (has telemetry? a final file?); compact after the next.
        _compact_after_listing(monkeypatch, directory, skip=1)
        r = api.get(f"{V1}/sessions/{sid}/export", "ther1", params={"format": fmt})
        monkeypatch.undo()
        assert r.status_code == 200, (fmt, r.status_code, r.text[:300])
        assert not list(directory.glob("seg-*")), "the compaction did not run in the read"
        if fmt == "parquet":
            import io

            import pyarrow.parquet as pq

            table = pq.read_table(io.BytesIO(r.content))
            np.testing.assert_array_equal(table.column("tick").to_numpy(), np.arange(n))
        elif fmt == "csv":
            assert len(r.text.splitlines()) == n + 1
        else:
            assert r.text.count("\n") > n
        writer.close()
