"""What every bus process (ECU, plant) does the same way at its edges: SIGINT/SIGTERM are
normal stops, and the stop summary goes to stdout as one JSON line (and to a file). The
real-time settings are dbc.realtime."""

import json
import signal


def stop_on_signals(target) -> None:
    """SIGINT and SIGTERM set `target.stop_requested`; the process's loop ends at its next check."""
    def _stop(signum, frame):
        target.stop_requested = True
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)


def emit_summary(summary: dict, path: str | None = None) -> None:
    text = json.dumps(summary)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")
    print(text, flush=True)


class FixedLog:
    """Rows of floats kept for the stop summary in memory allocated once (up to `capacity` rows,
    later ones dropped and counted), so that a long run's RSS does not grow with its log."""

    def __init__(self, capacity: int, width: int):
        import numpy as np
        self._rows = np.full((capacity, width), np.nan)
        self.count = 0
        self.dropped = 0

    def __len__(self) -> int:
        return self.count

    def append(self, row) -> None:
        if self.count < len(self._rows):
            self._rows[self.count] = [float("nan") if v is None else v for v in row]
            self.count += 1
        else:
            self.dropped += 1

    def last_row(self):
        """The latest row as a writable view (None when empty)."""
        return self._rows[self.count - 1] if self.count else None

    def tolist(self) -> list:
        """The rows as JSON-ready lists (NaN, a missing value, as None)."""
        return [[None if v != v else v for v in row] for row in self._rows[:self.count].tolist()]
