"""Pack and unpack by message name with cantools; E2E on transmit, every check on receive.

The packer sets the alive counter and the CRC (computed last, as opendbc's CANPacker).
The receiver checks DLC, CRC, counter progression and signal ranges, never takes
values from a bad frame, counts each kind of rejection, and keeps each message's reception
time (as opendbc's parser does). The freshness limits the processes apply are in
docs/can-contract.md §3.1.
"""

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import can
import cantools

from dbc import DBC_PATH, e2e, integrity
from dbc.limits import RX_COUNTER_FAIL_LIMIT, RX_TIMEOUT_CYCLE_MULTIPLE

COUNTER_SIGNAL = "alive_counter"
CRC_SIGNAL = "crc8"
# A forward counter jump of up to this many is accepted (up to 2 lost frames);
# 0 is a repeated (stale) frame, more is a wrong sequence.
COUNTER_MAX_DELTA = 3
# ... unless the message was away longer than the counter window (this many of its periods):
# then any number of frames may be lost, the counter says nothing, the first good frame resynchronises
COUNTER_WINDOW_PERIODS = COUNTER_MAX_DELTA + 0.5
# an identical copy of the frame accepted last, within this many periods of it, is a duplicate (counted,
# not used, not a rejection: the ECU sends each command twice, dbc.messages.COMMAND_COPIES); later it is
# a repeated counter (a frozen sender)
DUPLICATE_WITHIN_PERIODS = 0.5
# this many refused jumps in a row that follow each other, with nothing of the followed stream between
# them and no conflict active: the same sender after a loss, followed from the last of them (issue #11's
# "resync to the sender producing a consistent stream"; a second sender interleaves and never gets there)
RESYNC_JUMP_FRAMES = 3
# Rejection kinds, in the order the checks run (conflict: dbc.integrity).
REJECT_KINDS = ("unknown_id", "dlc", "crc", "conflict", "counter_repeated", "counter_jump", "range", "early")


class ContractError(Exception):
    """The DBC is missing, malformed or breaks the project's E2E layout rules."""


ROLLOVER, SATURATING = "Rollover", "Saturating"     # DBC signal attribute CounterMode


def counter_mode(db_signal) -> str | None:
    """The DBC's CounterMode of a signal: Rollover (sent mod 2^length), Saturating, or None."""
    attrs = db_signal.dbc.attributes if db_signal.dbc else {}
    if "CounterMode" not in attrs:
        return None
    attr = attrs["CounterMode"]
    value = attr.value
    if isinstance(value, int):
        value = attr.definition.choices[value]
    return value if value in (ROLLOVER, SATURATING) else None


def rollover_modulo(db_signal) -> int | None:
    """2^length for a Rollover counter, else None."""
    return 2 ** db_signal.length if counter_mode(db_signal) == ROLLOVER else None


@dataclass(frozen=True)
class MessageSpec:
    name: str
    frame_id: int
    length: int
    cycle_time_s: float | None
    data_id: int | None            # None: not E2E protected
    senders: tuple
    db_message: object = field(repr=False, compare=False)


class Contract:
    """The DBC, loaded strictly, with per-message E2E data id and cycle time."""

    def __init__(self, path: Path | str = DBC_PATH):
        path = Path(path)
        if not path.is_file():
            raise ContractError(f"DBC file not found: {path}; pass --dbc with the path of hil_nmpc.dbc")
        try:
            self.db = cantools.database.load_file(str(path), strict=True)
        except Exception as exc:  # cantools raises several parser/format error types
            raise ContractError(f"cannot load DBC {path} strictly: {str(exc).splitlines()[0]}; fix the file or pass another --dbc") from None
        self.path = path
        self.specs = {}
        for message in self.db.messages:
            attrs = message.dbc.attributes if message.dbc else {}
            data_id = attrs["E2EDataID"].value if "E2EDataID" in attrs else 0
            names = {s.name for s in message.signals}
            protected = COUNTER_SIGNAL in names and CRC_SIGNAL in names
            if protected:
                counter, crc = message.get_signal_by_name(COUNTER_SIGNAL), message.get_signal_by_name(CRC_SIGNAL)
                if (counter.start, counter.length, crc.start, crc.length, message.length) != (52, 4, 56, 8, 8):
                    raise ContractError(f"{message.name}: E2E signals must be alive_counter 52|4 and crc8 56|8 in an 8-byte frame")
                if not data_id:
                    raise ContractError(f"{message.name}: E2E protected message needs a non-zero E2EDataID attribute")
            cycle = message.cycle_time / 1000.0 if message.cycle_time else None
            self.specs[message.name] = MessageSpec(message.name, message.frame_id, message.length, cycle,
                                                   data_id if protected else None, tuple(message.senders), message)
        self.by_id = {spec.frame_id: spec for spec in self.specs.values()}
        # (message, signal) -> modulo of the Rollover counters: packed mod 2^length, compared modulo it
        self.rollover = {(m.name, sig.name): mod for m in self.db.messages for sig in m.signals
                         if (mod := rollover_modulo(sig)) is not None}

    def spec(self, name: str) -> MessageSpec:
        try:
            return self.specs[name]
        except KeyError:
            raise KeyError(f"no message {name!r} in {self.path.name}") from None

    def decode_raw(self, frame_id: int, data: bytes) -> dict:
        """Decode without any check (for tools that look at bad frames too)."""
        return self.db.decode_message(frame_id, data, decode_choices=False)


@lru_cache(maxsize=4)
def load_contract(path: str | None = None) -> Contract:
    return Contract(path or DBC_PATH)


class Packer:
    """Builds protected frames by message name; one alive counter per message."""

    def __init__(self, contract: Contract | None = None, signer=None):
        self.contract = contract or load_contract()
        self._counters = {}
        if signer is None:           # the process's SecOC profile, when it is on (dbc.secoc.configure)
            from dbc import secoc
            signer = secoc.process_signer()
        self.signer = signer         # dbc.secoc.Signer: the group frames of dbc.messages get their authenticator

    def pack(self, name: str, values: dict, counter: int | None = None, saturate: bool = False) -> can.Message:
        """Frame for `name`. `counter` forces the alive counter (messages of one sample share it);
        otherwise it advances by one per call. `saturate` clips values into the signal ranges
        (a sensor saturates); without it an out-of-range value raises ValueError."""
        spec = self.contract.spec(name)
        message = spec.db_message
        data = dict(values)
        for signal in message.signals:
            if signal.name in (COUNTER_SIGNAL, CRC_SIGNAL):
                continue
            if signal.name not in data:
                raise ValueError(f"{name}: missing value for signal {signal.name}")
            value = float(data[signal.name])
            if not math.isfinite(value):
                raise ValueError(f"{name}: non-finite value {value} for signal {signal.name}")
            modulo = self.contract.rollover.get((name, signal.name))
            if modulo is not None:
                value = value % modulo          # a Rollover counter (DBC CounterMode): any count fits
            if saturate:
                value = min(max(value, signal.minimum), signal.maximum)
            elif not signal.minimum - 1e-9 <= value <= signal.maximum + 1e-9:
                raise ValueError(f"{name}: {signal.name}={value} outside [{signal.minimum}, {signal.maximum}] {signal.unit or ''}")
            data[signal.name] = min(max(value, signal.minimum), signal.maximum)
        if spec.data_id is not None:
            if counter is None:
                counter = (self._counters.get(name, -1) + 1) % e2e.COUNTER_MODULO
            self._counters[name] = counter
            data[COUNTER_SIGNAL] = counter
            data[CRC_SIGNAL] = 0
        raw = bytearray(message.encode(data, scaling=True, strict=False))   # ranges checked above
        if spec.data_id is not None:
            e2e.protect(spec.data_id, raw)
        return can.Message(arbitration_id=spec.frame_id, data=raw, is_extended_id=False)


@dataclass
class _RxState:
    values: dict | None = None
    counter: int | None = None
    rx_time_s: float | None = None
    counter_fail: int = 0
    frames_ok: int = 0
    recent: dict = field(default_factory=dict)    # counter -> (bytes, position, time) of the frames accepted lately
    position: int = 0                             # the followed stream's counter, unwrapped
    newcomer: int | None = None                   # counter of the last frame refused as a jump
    newcomer_run: int = 0                         # refused jumps in a row that follow each other
    interleaved: bool = False                     # the followed stream gave a frame since the last refused jump
    rhythm: integrity.Rhythm | None = None        # arrival phase (the messages whose rhythm is checked)


class Receiver:
    """Validates every received frame; keeps the latest good values per message."""

    def __init__(self, contract: Contract | None = None, accept: tuple | None = None, clock=time.monotonic,
                 rhythm: tuple = (), lockstep: bool = False, on_payload_conflict=None):
        """`rhythm`: messages whose frames are refused when they come before their slot (dbc.integrity.Rhythm;
        real time only: in lockstep a sender runs as fast as its peer lets it). `lockstep`: see lockstep_mode.
        `on_payload_conflict(name, counter, now)`: told of every frame refused as a payload conflict
        (dbc.integrity.ConflictJudge.rival)."""
        self.contract = contract or load_contract()
        self.accept = set(accept) if accept else set(self.contract.specs)
        self.clock = clock
        self.rejected = Counter({kind: 0 for kind in REJECT_KINDS})
        self.lost_frames = 0
        self.resyncs = 0             # counters taken afresh after a gap longer than the window
        self.duplicates = 0          # identical copies of the frame accepted last (redundant transmission), not used
        self.conflicts = integrity.ConflictLog()
        self.intruders = integrity.ConflictLog()     # early frames: a second sender, refused, the followed stream intact
        self._state = {name: _RxState(rhythm=integrity.Rhythm() if name in rhythm else None) for name in self.accept}
        self.copies_any_gap = False
        self.on_payload_conflict = on_payload_conflict
        if lockstep:
            self.lockstep_mode()

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def feed(self, frame: can.Message, now: float | None = None):
        """Check one frame. Returns (name, values, counter) when accepted, else None."""
        spec = self.contract.by_id.get(frame.arbitration_id)
        if spec is None or spec.name not in self.accept or frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame:
            self.rejected["unknown_id"] += 1
            return None
        data = bytes(frame.data)
        if len(data) != spec.length or frame.dlc != spec.length:
            self.rejected["dlc"] += 1
            return None
        state = self._state[spec.name]
        counter = None
        advance = 0
        resynced = False
        now = self.clock() if now is None else now
        if spec.data_id is not None:
            if not e2e.check(spec.data_id, data):
                self.rejected["crc"] += 1
                return None
            counter = data[6] >> 4
            period = spec.cycle_time_s
            window = integrity.CONFLICT_WINDOW_PERIODS * period if period else 0.0
            if integrity.payload_conflict(state.recent.get(counter), data, state.position, now, window):
                self.rejected["conflict"] += 1          # same counter, other bytes: a second sender
                self.conflicts.note(spec.name, "payload", now)
                if self.on_payload_conflict is not None:
                    self.on_payload_conflict(spec.name, counter, now)
                return None
            gap = now - state.rx_time_s if state.rx_time_s is not None else 0.0
            if (state.counter is not None and period is not None and state.rx_time_s is not None
                    and gap > COUNTER_WINDOW_PERIODS * period):
                # the followed stream was silent longer than the window: take the first frame whose counter
                # a periodic sender could have reached in the gap (not one running ahead of it, as a replay
                # or a forged stream does); after twice the window, any frame
                delta = e2e.counter_delta(state.counter, counter)
                reachable = 0 < delta <= round(gap / period) + 1
                if reachable or gap > 2 * COUNTER_WINDOW_PERIODS * period:
                    self.resyncs += 1
                    state.recent.clear()
                    state.newcomer = None
                    if reachable:
                        # the counter the followed sender reached in the gap (< 16 periods: unambiguous): the
                        # stream's position goes on, and so does its rhythm. A receiver that stalled (the
                        # machine, not the sender) keeps the phase it knew instead of anchoring on its backlog
                        advance = delta
                    else:
                        resynced = True                  # any frame after a long silence: a new phase
                else:
                    state.newcomer = counter
                    self.rejected["counter_jump"] += 1
                    return None
            elif state.counter is not None:
                delta = e2e.counter_delta(state.counter, counter)
                if delta == 0:
                    first = state.recent.get(counter)
                    if first is not None and bytes(data) == first[0] and (
                            self.copies_any_gap or now - first[2] <= DUPLICATE_WITHIN_PERIODS * (period or 0.0)):
                        self.duplicates += 1                 # an identical copy: not a fault, not used
                        return None
                    self.rejected["counter_repeated"] += 1
                    state.counter_fail = min(state.counter_fail + 1, RX_COUNTER_FAIL_LIMIT)
                    return None
                if delta > COUNTER_MAX_DELTA:
                    # never switch to the newcomer while the followed stream is alive: a jump is refused.
                    # A jump that follows the previous refused one while the followed stream went on in
                    # between is a second consistent stream (divergence); RESYNC_JUMP_FRAMES of them in a row
                    # with nothing from the followed stream between them, and no conflict active, are the
                    # same sender after a loss (a receiver that fell behind sees no gap): follow it.
                    # A copy of the refused jump (COMMAND_COPIES) is no new evidence: it leaves the run as it is
                    if counter == state.newcomer:
                        self.rejected["counter_jump"] += 1
                        state.counter_fail = min(state.counter_fail + 1, RX_COUNTER_FAIL_LIMIT)
                        return None
                    follows = state.newcomer is not None and 0 < e2e.counter_delta(state.newcomer, counter) <= COUNTER_MAX_DELTA
                    state.newcomer = counter
                    if follows and state.interleaved:
                        state.newcomer_run = 1
                        self.rejected["conflict"] += 1
                        self.conflicts.note(spec.name, "divergence", now)
                        state.interleaved = False
                        return None
                    state.newcomer_run = state.newcomer_run + 1 if follows else 1
                    state.interleaved = False
                    if state.newcomer_run < RESYNC_JUMP_FRAMES or self.conflicts.active(now, (spec.name,)) is not None:
                        self.rejected["counter_jump"] += 1
                        state.counter_fail = min(state.counter_fail + 1, RX_COUNTER_FAIL_LIMIT)
                        return None
                    self.resyncs += 1
                    resynced = True
                    state.recent.clear()
                    state.newcomer, state.newcomer_run, delta = None, 0, 0
                advance = delta
        values = spec.db_message.decode(data, decode_choices=False)
        for signal in spec.db_message.signals:
            value = values[signal.name]
            if not signal.minimum - 1e-9 <= value <= signal.maximum + 1e-9:
                self.rejected["range"] += 1
                return None
        if state.rhythm is not None and counter is not None and spec.cycle_time_s:
            if resynced:
                state.rhythm.reset()
            if state.rhythm.early(state.position + advance, now, spec.cycle_time_s):
                self.rejected["early"] += 1            # before its slot: not the followed sender (dbc.integrity)
                self.intruders.note(spec.name, "early", now)
                return None
        state.counter = counter
        state.interleaved = True
        self.lost_frames += max(advance - 1, 0)
        state.position += advance
        if counter is not None:
            state.recent[counter] = (bytes(data), state.position, now)
        state.counter_fail = max(state.counter_fail - 1, 0)
        state.values = values
        state.rx_time_s = now
        state.frames_ok += 1
        return spec.name, values, counter

    def lockstep_mode(self) -> None:
        """From here on, frames of a lockstep run (or a trace found to be one): no rhythm rule, and an
        identical copy of the frame accepted last is a duplicate however late it comes. Wall time says
        nothing of a lockstep sender's sequence: on a loaded machine the ECU's second command copy
        reached the bus 86 ms after the first, and was refused as a repeated counter."""
        self.copies_any_gap = True
        for state in self._state.values():
            state.rhythm = None

    def conflict(self, now: float, names=None):
        """(duration_s, cause) of a conflict still active on `names` (dbc.integrity.ConflictLog), or None."""
        return self.conflicts.active(now, names)

    def latest(self, name: str):
        state = self._state[name]
        return state.values

    def age_s(self, name: str, now: float | None = None) -> float:
        state = self._state[name]
        if state.rx_time_s is None:
            return math.inf
        return (self.clock() if now is None else now) - state.rx_time_s

    def is_valid(self, name: str, now: float | None = None, timeout_multiple: float = RX_TIMEOUT_CYCLE_MULTIPLE) -> bool:
        """Fresh within `timeout_multiple` cycle times (DBC GenMsgCycleTime) and counter healthy."""
        spec = self.contract.spec(name)
        state = self._state[name]
        if state.values is None or state.counter_fail >= RX_COUNTER_FAIL_LIMIT:
            return False
        if spec.cycle_time_s is None:
            return True
        return self.age_s(name, now) <= timeout_multiple * spec.cycle_time_s

    def stats(self) -> dict:
        return {"rejected": dict(self.rejected), "rejected_total": self.rejected_total, "lost_frames": self.lost_frames,
                "resyncs": self.resyncs, "duplicates": self.duplicates, "conflicts": self.conflicts.stats(),
                "intruders": self.intruders.stats(),
                "rhythm_reanchors": sum(s.rhythm.reanchors for s in self._state.values() if s.rhythm is not None),
                "accepted": {name: state.frames_ok for name, state in self._state.items()}}
