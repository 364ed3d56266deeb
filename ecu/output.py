"""The ECU's one output path: frames to the bus, and the send slot of a cycle's command.

A cycle's command goes out once, at a fixed instant after the tick (the send slot), or at
once when it is ready later. Two threads may send it: the solver thread a feasible command
the moment its C call returns (no hand-over to the scheduler in between), the scheduler a
fallback step or a FAULT command when the solve is late or refused. OutputSlot decides
which one, under a lock that guards only its two fields: the wait for the instant and the
bus write happen outside it (docs/timing.md §2).

    slot.open(k, tick + slot)       scheduler, at the tick
    slot.deliver(k, angle, brake)   solver thread: sends if the slot is still open for k, and takes it
    slot.close(k)                   scheduler, at the send deadline: True if the solver took it
"""

import threading
import time

from dbc.bus import send_frames
from ecu.scheduler import sleep_until


class FrameWriter:
    """Frames to the bus from either thread, one write at a time; a failed write is counted,
    never raised (the cycle goes on, and the plant's gate judges what arrives)."""

    def __init__(self, bus):
        self.bus = bus
        self.errors = 0
        self._lock = threading.Lock()

    def write(self, frames) -> float:
        """Hand the frames to the bus now; returns the monotonic time they were handed over."""
        with self._lock:
            self.errors += send_frames(self.bus, frames)
        return time.monotonic()

    def write_at(self, frames, at_s: float | None) -> float:
        """Hand the frames to the bus at the monotonic instant at_s (at once when it has passed,
        or when None). The frames are packed before: only the write happens at the instant."""
        if at_s is not None:
            sleep_until(at_s)
        return self.write(frames)


class OutputSlot:
    """Who sends cycle k's command: the solver thread while the slot is open, else the scheduler."""

    def __init__(self, writer: FrameWriter, command_frames):
        self.writer = writer
        self.command_frames = command_frames     # (k, angle_rad, brake_nm) -> the cycle's command frames
        self._lock = threading.Lock()
        self._open = None            # (cycle, send instant) the solver thread may still send for
        self._taken = None           # the last cycle whose command the solver thread took

    def open(self, k: int, at_s: float) -> None:
        with self._lock:
            self._open = (k, at_s)

    def deliver(self, k: int, angle_rad: float, brake_nm) -> float | None:
        """Solver thread: send cycle k's command at its send slot (at once when later) if the slot
        is still open; returns the send time, or None when the scheduler has closed it (the
        fallback has gone out instead)."""
        frames = self.command_frames(k, angle_rad, brake_nm)     # packed before the instant
        with self._lock:
            if self._open is None or self._open[0] != k:
                return None
            at_s, self._open, self._taken = self._open[1], None, k
        return self.writer.write_at(frames, at_s)

    def close(self, k: int) -> bool:
        """Scheduler, at the send deadline: no command for k from the solver thread after this.
        True when the solver thread has taken the slot (its command is out or going out)."""
        with self._lock:
            self._open = None
            return self._taken == k
