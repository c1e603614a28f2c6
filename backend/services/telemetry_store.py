"""Crash-safe columnar telemetry: every channel at the control rate, as Parquet files.

Layout of one session's directory::

    meta.json                     columns, dt, clocks at start (written once, atomically)
    seg-000042.parquet            ≤ ``segment_rows`` ticks (0.25 s at 1 kHz), fsync'ed + renamed
    chunk-000000-000239.parquet   segments 0..239 merged (better compression, fewer files)
    telemetry.parquet             the whole session, written when the session ends or on recovery

Every file appears under its final name only once it is complete (write ``*.tmp``, fsync,
rename, fsync the directory), so every visible file is readable and a ``kill -9`` loses at most
the rows not yet in a segment (≤ ``segment_rows`` ticks) plus the one being written. A crash
between writing a merged file and deleting its parts leaves duplicates; readers and
:func:`recover` resolve them by the segment numbers in the names (a merged file wins).

Numbers are stored as float32 with BYTE_STREAM_SPLIT + zstd (``t_s`` float64, ``tick`` int64
delta-encoded); text columns (``mode``, ``fault`` when they are strings) dictionary-encoded.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from numpy.typing import NDArray

log = logging.getLogger(__name__)

FINAL_NAME = "telemetry.parquet"
META_NAME = "meta.json"
SEGMENT_RE = re.compile(r"^seg-(\d{6,})\.parquet$")
CHUNK_RE = re.compile(r"^chunk-(\d{6,})-(\d{6,})\.parquet$")
#: Columns kept at full precision (float64 / int64); everything else numeric is float32.
FLOAT64_COLUMNS: frozenset[str] = frozenset({"t_s"})
INT_COLUMNS: frozenset[str] = frozenset({"tick"})
ZSTD_LEVEL = 6
ROW_GROUP_ROWS = 65_536


class TelemetryError(RuntimeError):
    """Telemetry could not be written (disk full, bad directory...); the session must stop."""


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_meta(directory: Path, meta: Mapping[str, Any]) -> None:
    text = json.dumps(meta, indent=1).encode()
    _atomic_write(directory / META_NAME, lambda h: h.write(text))


def _atomic_write(path: Path, write: Any) -> None:
    """``write(handle)`` into ``path.tmp``, fsync, rename to ``path``, fsync the directory."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        write(handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _schema(
    columns: Sequence[str], string_columns: Iterable[str], meta: Mapping[str, str]
) -> pa.Schema:
    strings = set(string_columns)
    fields = []
    for name in columns:
        if name in strings:
            fields.append(pa.field(name, pa.dictionary(pa.int16(), pa.string())))
        elif name in INT_COLUMNS:
            fields.append(pa.field(name, pa.int64()))
        elif name in FLOAT64_COLUMNS:
            fields.append(pa.field(name, pa.float64()))
        else:
            fields.append(pa.field(name, pa.float32()))
    return pa.schema(fields, metadata={k.encode(): v.encode() for k, v in meta.items()})


def write_options(schema: pa.Schema) -> dict[str, Any]:
    """Parquet options of every telemetry file: float BYTE_STREAM_SPLIT, int delta, zstd."""
    encodings: dict[str, str] = {}
    for f in schema:
        if pa.types.is_floating(f.type):
            encodings[f.name] = "BYTE_STREAM_SPLIT"
        elif pa.types.is_integer(f.type):
            encodings[f.name] = "DELTA_BINARY_PACKED"
    dictionary = [f.name for f in schema if pa.types.is_dictionary(f.type)]
    return {
        "compression": "zstd",
        "compression_level": ZSTD_LEVEL,
        "use_dictionary": dictionary,
        "column_encoding": encodings,
        "write_statistics": False,
    }


def write_table_atomic(
    path: Path, table: pa.Table, *, row_group_rows: int = ROW_GROUP_ROWS
) -> None:
    """Write ``table`` as one Parquet file under ``path``, complete or not at all.

    The encoder writes to the file natively (a path, not a Python file object): through a
    Python file it takes the GIL back for every small write, and the session worker's 1 kHz
    loop thread shares that GIL (a thread spinning beside a segment write waited up to 1.8 ms
    for it, median over 40 writes; 0.6 ms now)."""
    options = write_options(table.schema)
    tmp = path.with_name(path.name + ".tmp")
    with pq.ParquetWriter(str(tmp), table.schema, **options) as writer:
        writer.write_table(table, row_group_size=row_group_rows)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


@dataclass(frozen=True)
class TelemetryFiles:
    """The readable files of a session directory, in tick order, duplicates resolved."""

    final: Path | None
    parts: tuple[Path, ...]  # chunks and segments (when there is no final file)
    stale: tuple[Path, ...]  # files superseded by a merged one (safe to delete)
    temporary: tuple[Path, ...]  # unfinished ``*.tmp`` files (never readable by contract)

    @property
    def readable(self) -> tuple[Path, ...]:
        return (self.final,) if self.final is not None else self.parts


def list_files(directory: Path) -> TelemetryFiles:
    """Classify a session directory's files (see the module docstring)."""
    directory = Path(directory)
    if not directory.is_dir():
        return TelemetryFiles(None, (), (), ())
    names = sorted(p.name for p in directory.iterdir())
    temporary = tuple(directory / n for n in names if n.endswith(".tmp"))
    chunks: list[tuple[int, int, str]] = []
    segments: list[tuple[int, str]] = []
    for name in names:
        if m := CHUNK_RE.match(name):
            chunks.append((int(m.group(1)), int(m.group(2)), name))
        elif m := SEGMENT_RE.match(name):
            segments.append((int(m.group(1)), name))
    if FINAL_NAME in names:
        stale = tuple(directory / n for *_, n in chunks) + tuple(directory / n for _, n in segments)
        return TelemetryFiles(directory / FINAL_NAME, (), stale, temporary)
    covered: list[tuple[int, int]] = [(a, b) for a, b, _ in chunks]
    parts: list[tuple[int, Path]] = [(a, directory / n) for a, _, n in chunks]
    stale_list: list[Path] = []
    for seq, name in segments:
        if any(a <= seq <= b for a, b in covered):
            stale_list.append(directory / name)
        else:
            parts.append((seq, directory / name))
    parts.sort(key=lambda item: item[0])
    return TelemetryFiles(None, tuple(p for _, p in parts), tuple(stale_list), temporary)


def read_meta(directory: Path) -> dict[str, Any]:
    """The session's ``meta.json`` (columns, dt_s, clocks at start); {} if absent."""
    path = Path(directory) / META_NAME
    if not path.exists():
        return {}
    data: dict[str, Any] = json.loads(path.read_text())
    return data


#: How often a reader re-lists the directory when a listed file vanished before it was opened
#: (the writer merged it into a chunk or ``telemetry.parquet`` meanwhile) or the listing had a
#: gap; each retry sees the newer, merged files.
SNAPSHOT_ATTEMPTS = 20


def _contiguous(parts: Sequence[Path]) -> bool:
    """The parts cover consecutive segment numbers from 0 (a listing that raced with a merge
    may miss a file; the writer itself never leaves a gap)."""
    expected = 0
    for p in parts:
        if m := CHUNK_RE.match(p.name):
            first, last = int(m.group(1)), int(m.group(2))
        elif m := SEGMENT_RE.match(p.name):
            first = last = int(m.group(1))
        else:
            return False
        if first != expected:
            return False
        expected = last + 1
    return True


@contextlib.contextmanager
def open_snapshot(directory: Path) -> Iterator[tuple[TelemetryFiles, list[pa.NativeFile]]]:
    """The readable files of ``directory`` as one consistent set, all opened.

    The writer merges segments into chunks during a session and everything into
    ``telemetry.parquet`` at the end, deleting the parts after the merged file is in place. A
    reader that lists and then opens file by file can meet a part that is gone. Here every
    listed file is opened before any is read; if one has vanished, or the parts leave a gap,
    the directory is listed again (the merged file that replaced them is there by then). An
    open file stays readable after the writer unlinks it (POSIX), so the set read is the one
    listed, complete up to the last segment written at that moment.
    """
    directory = Path(directory)
    for attempt in range(SNAPSHOT_ATTEMPTS):
        files = list_files(directory)
        last = attempt == SNAPSHOT_ATTEMPTS - 1
        if files.final is None and not last and not _contiguous(files.parts):
            time.sleep(0.001 * (attempt + 1))
            continue
        handles: list[pa.NativeFile] = []
        try:
            for path in files.readable:
                handles.append(pa.OSFile(str(path), "rb"))
        except FileNotFoundError:
            for h in handles:
                h.close()
            if last:
                raise
            time.sleep(0.001 * (attempt + 1))
            continue
        try:
            yield files, handles
        finally:
            for h in handles:
                h.close()
        return
    raise AssertionError("unreachable")  # pragma: no cover


def read_table(directory: Path) -> pa.Table:
    """All telemetry recorded so far, in tick order (works during and after a session, also
    while the writer merges files: see :func:`open_snapshot`)."""
    with open_snapshot(Path(directory)) as (_, handles):
        tables = [pq.read_table(h) for h in handles]
    if not tables:
        meta = read_meta(Path(directory))
        columns = meta.get("columns", [])
        return _schema(columns, meta.get("string_columns", []), {}).empty_table()
    if len(tables) == 1:
        return tables[0]
    return pa.concat_tables(tables, promote_options="permissive")


def read_columns(directory: Path, *, as_stored: bool = False) -> dict[str, NDArray[Any]]:
    """Telemetry as ``column name → numpy array``: numbers as float64 (``as_stored``: in their
    stored type, float32 mostly — half the memory, for exports), text as str objects."""
    table = read_table(directory)
    out: dict[str, NDArray[Any]] = {}
    for name in table.column_names:
        col = table.column(name)
        if pa.types.is_dictionary(col.type) or pa.types.is_string(col.type):
            out[name] = np.asarray(col.to_pylist(), dtype=object)
        elif as_stored:
            out[name] = col.to_numpy()
        else:
            out[name] = col.to_numpy().astype(np.float64)
    return out


def iter_csv(directory: Path, *, batch_rows: int = 65_536) -> Iterator[bytes]:
    """The telemetry as CSV (header = column names), in pieces: constant memory, any length."""
    with open_snapshot(Path(directory)) as (_, handles):
        yield from _csv_pieces(handles, batch_rows)


def _csv_pieces(handles: Sequence[pa.NativeFile], batch_rows: int) -> Iterator[bytes]:
    first = True
    for handle in handles:
        for batch in pq.ParquetFile(handle).iter_batches(batch_size=batch_rows):
            if any(pa.types.is_dictionary(f.type) for f in batch.schema):
                batch = pa.RecordBatch.from_arrays(
                    [
                        c.cast(pa.string()) if pa.types.is_dictionary(c.type) else c
                        for c in batch.columns
                    ],
                    names=batch.schema.names,
                )
            sink = io.BytesIO()
            pacsv.write_csv(batch, sink, write_options=pacsv.WriteOptions(include_header=first))
            first = False
            yield sink.getvalue()


def disk_bytes(directory: Path) -> int:
    """Bytes of the readable telemetry files (what a session costs on disk)."""
    with open_snapshot(Path(directory)) as (_, handles):
        return sum(h.size() for h in handles)


@dataclass
class RecoveryResult:
    """What :func:`recover` found: JSON-able via :meth:`as_dict`."""

    ticks: int
    duration_s: float
    telemetry_files: list[str]
    merged_parts: int
    removed_temporary: int
    removed_unreadable: list[str] = field(default_factory=list)
    last_t_s: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "duration_s": self.duration_s,
            "last_t_s": self.last_t_s,
            "telemetry_files": self.telemetry_files,
            "merged_parts": self.merged_parts,
            "removed_temporary": self.removed_temporary,
            "removed_unreadable": self.removed_unreadable,
        }


def finalize(directory: Path) -> Path | None:
    """Merge every part into ``telemetry.parquet`` and delete the parts. Idempotent."""
    directory = Path(directory)
    files = list_files(directory)
    if files.final is None and files.parts:
        # One part in memory at a time (a chunk is 60 s): any session length fits.
        schema = pq.read_schema(files.parts[-1])  # the last part has the final metadata
        options = write_options(schema)
        parts = files.parts

        def write(handle: Any) -> None:
            with pq.ParquetWriter(handle, schema, **options) as writer:
                pending: list[pa.Table] = []  # small segments gathered into big row groups
                rows = 0
                for part in parts:
                    table = pq.read_table(part).replace_schema_metadata(schema.metadata)
                    pending.append(table.cast(schema))
                    rows += table.num_rows
                    if rows >= ROW_GROUP_ROWS:
                        writer.write_table(pa.concat_tables(pending), row_group_size=ROW_GROUP_ROWS)
                        pending, rows = [], 0
                if pending:
                    writer.write_table(pa.concat_tables(pending), row_group_size=ROW_GROUP_ROWS)

        _atomic_write(directory / FINAL_NAME, write)
        files = list_files(directory)
    for stale in files.stale:
        stale.unlink(missing_ok=True)
    return files.final


def recover(directory: Path) -> RecoveryResult:
    """After a crash: drop unfinished files, quarantine unreadable ones, merge the rest.

    Afterwards the directory holds only readable files (normally one ``telemetry.parquet``).
    """
    directory = Path(directory)
    files = list_files(directory)
    for tmp in files.temporary:
        tmp.unlink(missing_ok=True)
    unreadable: list[str] = []
    for part in files.readable:
        try:
            pq.read_metadata(part)
        except (OSError, pa.ArrowInvalid):
            # By construction this cannot happen (atomic renames); keep the bytes for forensics.
            part.rename(part.with_name(part.name + ".corrupt"))
            unreadable.append(part.name)
    merged = len(list_files(directory).parts)
    final = finalize(directory)
    ticks, last_t = 0, None
    if final is not None:
        table = pq.read_table(final, columns=["t_s"])
        ticks = table.num_rows
        if ticks:
            last_t = float(table.column("t_s")[ticks - 1].as_py())
    meta = read_meta(directory)
    dt_s = float(meta.get("dt_s", 0.001))
    return RecoveryResult(
        ticks=ticks,
        duration_s=ticks * dt_s,
        telemetry_files=[final.name] if final is not None else [],
        merged_parts=merged,
        removed_temporary=len(files.temporary),
        removed_unreadable=unreadable,
        last_t_s=last_t,
    )


class TelemetryWriter:
    """Appends one record per control tick; writes segments from a background thread.

    The control loop calls :meth:`append` (a copy into a preallocated buffer, no I/O); full
    buffers go to a writer thread that encodes (pyarrow releases the GIL), fsyncs and renames.
    Every ``chunk_segments`` segments are merged into a chunk file. Errors of the writer thread
    are raised as :class:`TelemetryError` by the next :meth:`append`/:meth:`close`.
    """

    def __init__(
        self,
        directory: Path,
        columns: Sequence[str],
        *,
        string_columns: Iterable[str] = (),
        dt_s: float = 0.001,
        segment_rows: int = 250,
        chunk_segments: int = 240,
        metadata: Mapping[str, Any] | None = None,
        on_segment: Callable[[NDArray[np.float64]], None] | None = None,
    ) -> None:
        if segment_rows < 1:
            raise ValueError(f"segment_rows must be ≥ 1, got {segment_rows}")
        if len(set(columns)) != len(columns):
            raise ValueError("columns: duplicate column names")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.columns = tuple(columns)
        strings = set(string_columns)
        unknown = strings - set(self.columns)
        if unknown:
            raise ValueError(f"string_columns not among columns: {sorted(unknown)}")
        self.string_columns = tuple(c for c in self.columns if c in strings)
        self.numeric_columns = tuple(c for c in self.columns if c not in strings)
        self._numeric_index = {c: i for i, c in enumerate(self.numeric_columns)}
        self.segment_rows = segment_rows
        self.chunk_segments = chunk_segments
        self.dt_s = dt_s
        # called by the writer thread with each segment's numeric rows once it is written
        # (work on the telemetry that must stay out of the control loop's thread)
        self.on_segment = on_segment
        meta: dict[str, Any] = dict(metadata or {})
        meta.update(
            columns=list(self.columns),
            string_columns=list(self.string_columns),
            dt_s=dt_s,
            segment_rows=segment_rows,
        )
        meta.setdefault("t0_unix_s", time.time())
        meta.setdefault("t0_monotonic_s", time.monotonic())
        self.meta = meta
        _atomic_write(
            self.directory / META_NAME, lambda h: h.write(json.dumps(meta, indent=1).encode())
        )
        self.schema = _schema(self.columns, self.string_columns, {"exoclinic": json.dumps(meta)})
        existing = list_files(self.directory)
        self._next_seq = self._max_seq(existing) + 1
        self._first_seq = self._next_seq
        # Segment buffers are recycled: the writer thread hands each one back once it is
        # written, so after the first few segments the loop thread never allocates (no mmap,
        # no first-touch page faults: both take the process's mm lock, which a thread blocked
        # on the disk can hold for tens of ms). A few are made, and touched, up front.
        self._free: queue.SimpleQueue[NDArray[np.float64]] = queue.SimpleQueue()
        for _ in range(SPARE_SEGMENT_BUFFERS):
            spare = np.empty((segment_rows, len(self.numeric_columns)), np.float64)
            spare.fill(0.0)  # touched now, not by the loop
            self._free.put(spare)
        self._new_buffer()
        self.rows_written = 0  # rows handed to the writer thread
        self._error: BaseException | None = None
        self._queue: queue.Queue[
            tuple[int, NDArray[np.float64], list[list[str]]] | dict[str, Any] | None
        ] = queue.Queue()
        self._pending_segments: list[tuple[int, Path]] = []
        self._closed = False
        self._thread = threading.Thread(target=self._writer, name="telemetry-writer", daemon=True)
        self._thread.start()

    def update_meta(self, **values: Any) -> None:
        """Add to the metadata (e.g. the clock at tick 0) before the first segment is written."""
        if self._next_seq != self._first_seq or self.rows_written:
            raise RuntimeError("update_meta after telemetry was written")
        self.meta.update(values)
        self.schema = self.schema.with_metadata({"exoclinic": json.dumps(self.meta)})
        # meta.json is rewritten (fsync'ed) by the writer thread, ahead of any segment: the
        # control loop calling this between two ticks does not wait for the disk.
        self._queue.put(dict(self.meta))

    @staticmethod
    def _max_seq(files: TelemetryFiles) -> int:
        seqs = [-1]
        for p in files.parts + files.stale:
            if m := SEGMENT_RE.match(p.name):
                seqs.append(int(m.group(1)))
            elif m := CHUNK_RE.match(p.name):
                seqs.append(int(m.group(2)))
        return max(seqs)

    def _new_buffer(self) -> None:
        try:
            self._numbers = self._free.get_nowait()  # zeroed by the writer thread
        except queue.Empty:  # the writer is behind: one more buffer (it joins the pool)
            self._numbers = np.zeros((self.segment_rows, len(self.numeric_columns)), np.float64)
        self._strings: list[list[str]] = [[] for _ in self.string_columns]
        self._rows = 0

    # -- the loop side ---------------------------------------------------------------------
    def append(self, record: Mapping[str, Any]) -> None:
        """One tick: ``record`` maps every column name to its value."""
        if self._error is not None:
            raise TelemetryError(f"telemetry writer failed: {self._error}") from self._error
        row = self._numbers[self._rows]
        index = self._numeric_index
        for name, value in record.items():
            i = index.get(name)
            if i is not None:
                row[i] = value
        for j, name in enumerate(self.string_columns):
            self._strings[j].append(str(record.get(name, "")))
        self._rows += 1
        if self._rows == self.segment_rows:
            self._hand_over()

    def append_row(self, numbers: NDArray[np.float64], strings: Sequence[str] = ()) -> None:
        """Fast path: ``numbers`` in the order of :attr:`numeric_columns`."""
        if self._error is not None:
            raise TelemetryError(f"telemetry writer failed: {self._error}") from self._error
        self._numbers[self._rows] = numbers
        for j, text in enumerate(strings):
            self._strings[j].append(text)
        self._rows += 1
        if self._rows == self.segment_rows:
            self._hand_over()

    def _hand_over(self) -> None:
        if self._rows == 0:
            return
        self._queue.put((self._next_seq, self._numbers[: self._rows], self._strings))
        self._next_seq += 1
        self.rows_written += self._rows
        self._new_buffer()

    def flush(self, *, wait: bool = True) -> None:
        """Write the partial buffer as a segment now (e.g. on pause, parent death)."""
        self._hand_over()
        if wait:
            self._queue.join()
        if self._error is not None:
            raise TelemetryError(f"telemetry writer failed: {self._error}") from self._error

    def close(self, *, finalize_file: bool = True) -> Path | None:
        """Flush, stop the writer thread, merge into ``telemetry.parquet``."""
        if self._closed:
            return list_files(self.directory).final
        self._closed = True
        self._hand_over()
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise TelemetryError(f"telemetry writer failed: {self._error}") from self._error
        return finalize(self.directory) if finalize_file else None

    # -- the writer thread -----------------------------------------------------------------
    def _table(self, numbers: NDArray[np.float64], strings: list[list[str]]) -> pa.Table:
        arrays: list[pa.Array] = []
        s_index = {c: j for j, c in enumerate(self.string_columns)}
        for f in self.schema:
            if f.name in s_index:
                arrays.append(pa.array(strings[s_index[f.name]], pa.string()).dictionary_encode())
                continue
            col = numbers[:, self._numeric_index[f.name]]
            if pa.types.is_integer(f.type):
                arrays.append(pa.array(np.rint(col).astype(np.int64)))
            elif f.type == pa.float64():
                arrays.append(pa.array(col))
            else:
                arrays.append(pa.array(col.astype(np.float32)))
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def _writer(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if isinstance(item, dict):
                    _write_meta(self.directory, item)
                elif self._error is None:
                    seq, numbers, strings = item
                    path = self.directory / f"seg-{seq:06d}.parquet"
                    write_table_atomic(path, self._table(numbers, strings))
                    self._pending_segments.append((seq, path))
                    if len(self._pending_segments) >= self.chunk_segments:
                        self._merge_chunk()
                    if self.on_segment is not None:
                        try:
                            self.on_segment(numbers)
                        except Exception:  # a reader's error is not a telemetry error
                            log.exception("telemetry on_segment callback failed")
                    if numbers.base is not None and numbers.base.shape[0] == self.segment_rows:
                        numbers.base.fill(0.0)  # as a new buffer: append() may skip columns
                        self._free.put(numbers.base)  # written and read: back to the loop
            except BaseException as exc:  # reported to the loop by the next append
                self._error = exc
            finally:
                self._queue.task_done()

    def _merge_chunk(self) -> None:
        first, last = self._pending_segments[0][0], self._pending_segments[-1][0]
        table = pa.concat_tables([pq.read_table(p) for _, p in self._pending_segments])
        write_table_atomic(self.directory / f"chunk-{first:06d}-{last:06d}.parquet", table)
        for _, p in self._pending_segments:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
        self._pending_segments = []


#: Segment buffers made (and touched) when a writer starts (see TelemetryWriter.__init__).
SPARE_SEGMENT_BUFFERS = 4


def raw_float32_bytes(rows: int, columns: int) -> int:
    """The yardstick for the storage target: every column as a bare float32."""
    return rows * columns * 4
