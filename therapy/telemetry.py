"""The telemetry of a session: its columns (docs/CONTRACTS.md), the numeric codes of the
``mode`` and ``fault`` columns, and the column store a headless run fills row by row."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from therapy.codes import MODE_CODES, MODE_NAMES
from therapy.device import FOOT_NAMES, TAXEL_NAMES
from therapy.safety import FAULT_CODES

FloatArray = NDArray[np.float64]
__all__ = ["FAULT_NAMES", "MODE_CODES", "MODE_NAMES", "Telemetry", "telemetry_columns"]

FAULT_NAMES: dict[int, str] = {v: k for k, v in FAULT_CODES.items()}


_JOINT_GROUPS: tuple[str, ...] = (
    "q_rad",
    "qd_rad_s",
    "q_ref_rad",
    "qd_ref_rad_s",
    "tau_device_nm",
    "tau_patient_nm",
    "tau_interaction_nm",
)


def telemetry_columns(joint_names: Sequence[str]) -> tuple[str, ...]:
    """The telemetry column names of a device, in CONTRACTS.md order."""
    cols = ["t_s", "tick", "lateness_s", "mode", "fault"]
    for group in _JOINT_GROUPS:
        cols += [f"{group}.{j}" for j in joint_names]
    cols += [f"plantar_n.{f}.{t}" for f in FOOT_NAMES for t in TAXEL_NAMES]
    cols += [f"grf_n.{f}" for f in FOOT_NAMES]
    cols += [f"cop_m.{f}.{ax}" for f in FOOT_NAMES for ax in ("x", "y")]
    cols += ["harness_n", "guidance_pct"]
    return tuple(cols)


class Telemetry:
    """Column store of the records: fixed-size float64 blocks, filled row by row.

    The next block is made ahead of need (`prepare`, which a paced loop calls in its slack
    time, a part at a time), so that starting a block costs the tick nothing."""

    def __init__(self, columns: Sequence[str], block_rows: int = 4096) -> None:
        self.columns = tuple(columns)
        self.block_rows = block_rows
        self._blocks: list[FloatArray] = []
        self._block = np.full((block_rows, len(self.columns)), np.nan)
        self._row = 0
        self.rows = 0
        self._spare: FloatArray | None = None
        self._spare_ready = 0  # rows of the spare block already set to NaN

    def prepare(self, max_rows: int | None = None) -> bool:
        """Make (``max_rows`` more rows of) the next block; True once it is complete."""
        if self._spare is None:
            self._spare = np.empty((self.block_rows, len(self.columns)))
            self._spare_ready = 0
        r0 = self._spare_ready
        if r0 < self.block_rows:
            r1 = self.block_rows if max_rows is None else min(self.block_rows, r0 + max_rows)
            self._spare[r0:r1] = np.nan
            self._spare_ready = r1
        return self._spare_ready == self.block_rows

    def next_row(self) -> FloatArray:
        if self._row == self.block_rows:
            self._next_block()
        r = self._block[self._row]
        self._row += 1
        self.rows += 1
        return r

    def reserve(self, n: int) -> FloatArray:
        """Up to ``n`` next rows of the current block (a view; at least one row), written by
        the caller and then counted with `commit`."""
        if self._row == self.block_rows:
            self._next_block()
        return self._block[self._row : min(self.block_rows, self._row + n)]

    def commit(self, n: int) -> None:
        """Count ``n`` rows of the last `reserve` as written."""
        self._row += n
        self.rows += n

    def _next_block(self) -> None:
        self.prepare()
        assert self._spare is not None
        self._blocks.append(self._block)
        self._block, self._spare = self._spare, None
        self._row = 0

    def array(self) -> FloatArray:
        parts = [*self._blocks, self._block[: self._row]]
        return np.concatenate(parts, axis=0) if parts else np.zeros((0, len(self.columns)))

    def as_columns(self) -> dict[str, FloatArray]:
        """Each column contiguous: rows of one (columns, rows) array filled block by block (one
        copy of the telemetry, where concatenating the blocks and then gathering each column
        made two)."""
        parts = [*self._blocks, self._block[: self._row]]
        out = np.empty((len(self.columns), sum(p.shape[0] for p in parts)))
        r = 0
        for p in parts:
            out[:, r : r + p.shape[0]] = p.T
            r += p.shape[0]
        return {c: out[i] for i, c in enumerate(self.columns)}
