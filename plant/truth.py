"""Ground-truth recorder: every plant step's full state, forces and actuator values to CSV.

Rows go into preallocated numpy chunks (a few microseconds per row, no allocation in the
loop); text formatting (~15 us per row in CPython) happens in write_pending()/flush()/close().
The plant calls write_pending() every tick and flush() every second, so a crash loses at most
the last second of ground truth. The file is a
plain CSV: one header line with the column names (SI units in the names, documented in
plant.vehicle.TRUTH_COLUMNS), then one line per step.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from plant.vehicle import TRUTH_COLUMNS


class TruthRecorder:
    """TruthRecorder(path); .append(sim) or .append(row); .flush(); .close() (or use `with`)."""

    def __init__(self, path, columns=TRUTH_COLUMNS, chunk_rows: int = 8192, float_format: str = "%.9g"):
        self.path = Path(path)
        self.columns = tuple(columns)
        self._ncol = len(self.columns)
        self._chunk_rows = int(chunk_rows)
        self._full: list[np.ndarray] = []
        self._chunk = np.empty((self._chunk_rows, self._ncol))
        self._n = 0                      # rows used in the current chunk
        self.rows_written = 0
        self.rows_appended = 0
        self._line_fmt = ",".join([float_format] * self._ncol) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", newline="")
        self._fh.write(",".join(self.columns) + "\n")
        self.closed = False

    def append(self, row) -> None:
        """Add one row: a VehicleSim (its truth_values()), a dict keyed by column, or a sequence."""
        values = getattr(row, "truth_values", None)
        if values is not None:
            row = values()
        elif isinstance(row, dict):
            row = [row[c] for c in self.columns]
        if self._n == self._chunk_rows:
            self._full.append(self._chunk)
            self._chunk = np.empty((self._chunk_rows, self._ncol))
            self._n = 0
        self._chunk[self._n] = row
        self._n += 1
        self.rows_appended += 1

    def write_pending(self) -> None:
        """Format every buffered row into the file's buffer (no flush): called each plant tick,
        a couple of rows at ~15 us each, so the text never piles up for the end of the run."""
        if self.closed:
            return
        fmt = self._line_fmt
        write = self._fh.write
        for block in self._full + [self._chunk[: self._n]]:
            if len(block):
                write("".join([fmt % tuple(r) for r in block.tolist()]))
                self.rows_written += len(block)
        self._full = []
        self._n = 0

    def flush(self) -> None:
        """Format and write every buffered row, then flush the file (to the OS: a crash of the
        process after this loses nothing written so far)."""
        if self.closed:
            return
        self.write_pending()
        self._fh.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.flush()
        self._fh.close()
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_truth_csv(path) -> tuple[tuple[str, ...], np.ndarray]:
    """(columns, data) of a truth CSV file."""
    with open(path) as fh:
        columns = tuple(fh.readline().strip().split(","))
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return columns, data


__all__ = ["TruthRecorder", "read_truth_csv"]
