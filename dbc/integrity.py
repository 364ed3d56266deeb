"""Keyless integrity rules: conflicting streams and implausible state samples (issue #12, item 1).

E2E (counter + CRC) catches faults, not a second sender: anyone on the bus can compute a valid
frame. Without keys a receiver can still notice that two senders are at work and refuse to follow
the newcomer. These rules are shared by the live receivers (dbc.codec.Receiver in both processes,
ecu.inputs, plant.gate) and by `hil analyze` (tools/analysis/integrity.py); docs/can-contract.md §3.2.

Conflict (a counted reject kind of the receiver):
  - payload: a frame with the counter of a frame accepted less than CONFLICT_WINDOW_PERIODS of its
    periods ago, but other bytes. One sender never does that (a counter value comes back only
    after 16 periods); an identical copy is a duplicate, not a conflict.
  - divergence: a counter jump (beyond the accepted forward window) that follows the previous
    jumped frame, i.e. a second consistent stream, while the followed one is alive.
  The receiver never switches to the newcomer while the stream it follows is alive; it does only
  after that stream has been silent for the counter window (dbc.codec.COUNTER_WINDOW_PERIODS).
  A conflict lasts until none was seen for CONFLICT_CLEAR_S.

Rhythm (real time only, the messages a receiver is told to watch): a periodic sender never sends a
frame before its slot. The slot of a frame is the earliest arrival phase (reception time - stream
position x period) of the last RHYTHM_WINDOW_FRAMES frames accepted (a frame a little early moves
the slot earlier by RHYTHM_SLOT_DESCENT_PERIODS at most, so the slot finds the jitter's floor but
frames slipping in within the tolerance cannot walk it quickly), plus its position x period; a
frame that would continue the stream but arrives more than RHYTHM_EARLY_PERIODS of a period
before its slot is not the followed sender's (judged once
RHYTHM_MIN_FRAMES spaced frames gave the phase): refused as `early` and counted as an intruder (not
a conflict: the followed stream stays intact and is not held). A sender that pre-empts every counter
(sends counter + 1 right after the genuine frame) is refused that way, and the genuine frame, at its
slot, is taken. RHYTHM_REANCHOR_FRAMES early frames in a row that follow each other with nothing of
the followed stream between them are the same sender at a new phase (it caught up after being late,
or restarted its schedule): followed from the last of them. A forger interleaves with the genuine
stream and never gets there. A gap resync whose counter the followed sender could have reached in
the gap keeps the stream's position and phase (a receiver that stalled is not a new phase).

Plausibility: a state sample must agree with the last accepted one (position against speed x
time, yaw against yaw rate, steering angle against its rate limit), within the tolerances below;
a jump is rejected and counted.
"""

import math
from collections import Counter, deque

from dbc.contract import VehicleState
from dbc.limits import ROAD_WHEEL_RATE_MAX_RADPS

CONFLICT_WINDOW_PERIODS = 8      # a counter value seen again within half its 16-value cycle: a second sender
CONFLICT_CLEAR_S = 0.2           # a conflict is over when none was seen for this long
CONFLICT_FAULT_S = 0.35          # the ECU holds on its plan this long (10 cycles) under a conflict, then FAULT
SUSTAINED_GAP_PERIODS = 2        # payload conflicts on a command stream at most this many of its periods apart are one
                                 # sustained stretch (`hil analyze`'s command_payload_conflict_s): a forger that steers
                                 # wins counter after counter, while random payloads that pass the CRC by chance (1 in
                                 # 256; a 2 kHz flood) meet a genuine counter a few times a second, not every cycle

RHYTHM_WINDOW_FRAMES = 64       # the slot is the earliest phase of this many accepted frames (0.64 s of VEH_*, 2.24 s of commands):
                                # it moves later only when all of them were late
RHYTHM_EARLY_PERIODS = 0.25     # a frame more than this many periods before its slot is early (2.5 ms VEH_*, 8.75 ms commands)
RHYTHM_MIN_FRAMES = 4           # judged once this many frames, each half a period or more after the one before, gave
                                # the phase (a sender's first frames may be late; a receiver that starts late gets a
                                # backlog in a burst, each frame less late than the one before)
RHYTHM_REANCHOR_FRAMES = 3      # early frames in a row, following each other, alone: the sender's new phase (within the
                                # receiver's forward counter window of 3, dbc.codec.COUNTER_MAX_DELTA)
RHYTHM_SLOT_DESCENT_PERIODS = 0.01  # a frame taken before its slot (within the tolerance) moves the slot earlier by at most
                                # this much of a period (0.1 ms VEH_*, 0.35 ms commands): an anchor taken from the first
                                # few frames is above the stream's true earliest phase by their jitter (the hour's soak:
                                # 1-2.6 ms), and a slot that never moved earlier refused genuine frames at the jitter's floor;
                                # a forger slipping in within the tolerance needs 75 frames, each a payload conflict, to
                                # walk the slot the 0.75 period a counter pre-emption needs

# plausibility tolerances: sensor noise (plant/params noise_*: 0.02 m, 0.001 rad, 0.0005 rad, 3 sigma),
# signal quantisation (x 2 mm) and the trapezoidal integration error over the sample gap, with room
PLAUSIBLE_POSITION_M = 0.10      # |position change - mean velocity x dt| per axis, plus ...
PLAUSIBLE_POSITION_MPS = 1.0     # ... this x dt (velocity change within the gap)
PLAUSIBLE_YAW_RAD = 0.01         # |yaw change - mean yaw rate x dt|, plus ...
PLAUSIBLE_YAW_RADPS = 0.2        # ... this x dt
PLAUSIBLE_STEER_MARGIN = 1.5     # steering change within rate limit x dt x this, plus ...
PLAUSIBLE_STEER_RAD = 0.005      # ... this (noise, quantisation)
PLAUSIBLE_MAX_DT_S = 0.2         # a sample more than this (sim time) after the last one, or before it, is a jump
PLAUSIBLE_ANCHOR_GAP_S = 0.2     # ... unless the stream was silent this long (receive clock): then it anchors anew
                                 # (not while a conflict or an intruder is active: it would anchor on the forger)
PLAUSIBLE_REANCHOR_SAMPLES = 5   # this many rejected samples in a row, consistent among themselves, with no
                                 # conflict active: the state really moved (a new scenario), follow it


def payload_conflict(previous, data: bytes, position: int, now: float, window_s: float) -> bool:
    """`previous` = (bytes, stream position, time) of the frame accepted with this counter, or None;
    `position` is the followed stream's now (its counter unwrapped). Within the window both in
    counter steps (a lockstep run goes through 16 values faster than 16 periods) and in time."""
    return (previous is not None and position - previous[1] < CONFLICT_WINDOW_PERIODS and now - previous[2] <= window_s
            and bytes(previous[0]) != bytes(data))


def sustained_s(times, max_gap_s: float) -> float:
    """The longest stretch of the sorted event `times` whose consecutive gaps are all at most max_gap_s."""
    longest, start, last = 0.0, None, None
    for t in times:
        if last is None or t - last > max_gap_s:
            start = t
        last = t
        longest = max(longest, t - start)
    return longest


class Rhythm:
    """The arrival phase of one followed stream; `early` judges a frame that would continue it."""

    def __init__(self):
        self.phases = deque(maxlen=RHYTHM_WINDOW_FRAMES)   # reception time - position x period of accepted frames
        self.reanchors = 0
        self._early_run = 0
        self._early_last = None           # stream position of the last early frame
        self._spaced = 0                  # frames that came at least half a period after the one before
        self._last_s = None               # reception time of the last frame taken

    def reset(self) -> None:
        """A resynchronised stream (a gap, a new sender): no phase known yet."""
        self.phases.clear()
        self._early_run, self._early_last = 0, None
        self._spaced, self._last_s = 0, None

    def early(self, position: int, now: float, period_s: float) -> bool:
        """True: a frame at stream `position` received at `now` came before its slot (refuse it).
        False: on time or late (it moves the phase), or the sender's new phase (re-anchored)."""
        phase = now - position * period_s
        if self._spaced >= RHYTHM_MIN_FRAMES and phase < min(self.phases) - RHYTHM_EARLY_PERIODS * period_s:
            follows = self._early_last is not None and position == self._early_last + 1
            self._early_run = self._early_run + 1 if follows else 1
            self._early_last = position
            if self._early_run < RHYTHM_REANCHOR_FRAMES:
                return True
            self.reanchors += 1
            self.reset()
        self._early_run, self._early_last = 0, None
        # a frame a little before the slot is taken and moves the slot earlier by RHYTHM_SLOT_DESCENT_PERIODS at most:
        # the jitter's floor is found, and frames slipping in within the tolerance cannot walk it towards a forger
        settled = self._spaced >= RHYTHM_MIN_FRAMES
        self.phases.append(max(phase, min(self.phases) - RHYTHM_SLOT_DESCENT_PERIODS * period_s) if settled else phase)
        if self._last_s is None or now - self._last_s >= 0.5 * period_s:
            self._spaced += 1
        self._last_s = now
        return False


class ConflictLog:
    """Conflict events per message: when the current episode began and the last one was seen."""

    def __init__(self, clear_s: float = CONFLICT_CLEAR_S):
        self.clear_s = clear_s
        self.counts = Counter()           # (message, kind) -> events
        self.episodes = 0                 # conflict episodes begun (any message)
        self.longest_s = 0.0              # the longest episode seen
        self._episode = {}                # message -> [first, last] time of the current episode

    def note(self, name: str, kind: str, now: float) -> None:
        self.counts[(name, kind)] += 1
        ep = self._episode.get(name)
        if ep is None or now - ep[1] > self.clear_s:
            self._episode[name] = [now, now]
            self.episodes += 1
        else:
            ep[1] = now
            self.longest_s = max(self.longest_s, now - ep[0])

    def active(self, now: float, names=None):
        """(duration_s, cause) of the longest conflict episode still active among `names`, or None."""
        best = None
        for name, (first, last) in list(self._episode.items()):
            if (names is None or name in names) and now - last <= self.clear_s:
                if best is None or now - first > best[0]:
                    best = (now - first, f"conflicting {name} stream (two senders)")
        return best

    def stats(self) -> dict:
        """{message: {payload|divergence: events}}; empty when there was no conflict."""
        out = {}
        for (name, kind), n in sorted(self.counts.items()):
            out.setdefault(name, {})[kind] = n
        return out


class ConflictJudge:
    """Whether the ECU can tell the senders apart under a conflict on the state stream. Told apart: a
    sample was refused as implausible (the other sender's do not follow the trusted chain) less than
    CONFLICT_CLEAR_S ago, and no sample used in that time met a rival frame (`rival`: a payload conflict
    on the counter of one of its frames). A rival after a used sample means the receiver took the first
    of two frames with that counter, unchecked, and cannot say it took the followed sender's: a plausible
    forger a little before the genuine slot wins every counter that way, and a mixed sample refused now
    and then is no evidence the chain is ours. Not told apart (e.g. both senders plausible): the conflict
    holds the ECU, and FAULT after CONFLICT_FAULT_S of it (counted from when it stopped being told apart)."""

    def __init__(self):
        self.told_apart_s = None          # the last implausible refusal under a conflict or an intruder
        self.rival_s = None               # the last rival frame to a used sample
        self.rivals = 0                   # rival frames to used samples
        self._rival_since_s = None        # the start of the current stretch of rivals
        self._used = {}                   # message -> the counters of its frames in the last used samples
        self.unresolved_longest_s = 0.0
        self.told_apart_checks = 0        # checks that found a conflict told apart

    def refused(self, now: float) -> None:
        self.told_apart_s = now

    def used(self, counters: dict) -> None:
        """A sample was used; `counters` {message: counter} of the frames it was built from."""
        for name, counter in counters.items():
            self._used.setdefault(name, deque(maxlen=CONFLICT_WINDOW_PERIODS)).append(counter)

    def rival(self, name: str, counter: int, now: float) -> None:
        """The receiver refused a frame of `name` with `counter` as a payload conflict (dbc.codec.Receiver)."""
        if counter in self._used.get(name, ()):
            self.rivals += 1
            if self.rival_s is None or now - self.rival_s > CONFLICT_CLEAR_S:
                self._rival_since_s = now
            self.rival_s = now

    def unresolved(self, conflict, now: float):
        """`conflict` (duration_s, cause) from the receiver, or None -> the same, shortened to the time not
        told apart, or None when there is none or it is told apart."""
        if conflict is None:
            return None
        rivalled = self.rival_s is not None and now - self.rival_s <= CONFLICT_CLEAR_S
        if self.told_apart_s is not None and now - self.told_apart_s <= CONFLICT_CLEAR_S and not rivalled:
            self.told_apart_checks += 1
            return None
        duration = conflict[0]
        if self.told_apart_s is not None:
            ended = self.told_apart_s + CONFLICT_CLEAR_S
            if rivalled:
                ended = min(ended, self._rival_since_s)
            duration = min(duration, now - ended)
        self.unresolved_longest_s = max(self.unresolved_longest_s, duration)
        return duration, conflict[1]


class StateGuard:
    """Plausibility and the conflict judge over one state stream, applied the same way by the ECU
    (ecu.inputs) and by `hil analyze` (tools/analysis/decoding.py): `frame` for every accepted state
    frame, `sample` for every assembled sample (True: use it)."""

    def __init__(self):
        self.plausibility = PlausibilityFilter()
        self.judge = ConflictJudge()
        self._counters = {}               # message -> counter of its frame accepted last

    def frame(self, name: str, counter) -> None:
        if counter is not None:
            self._counters[name] = counter

    def sample(self, state: VehicleState, now: float, contested: bool) -> bool:
        """`contested`: a conflict or an intruder is active on the state stream (no re-anchor to it)."""
        if self.plausibility.check(state, now, contested):
            self.judge.used(self._counters)
            return True
        if contested:
            self.judge.refused(now)       # the other sender's sample does not follow ours: told apart (unless rivalled)
        return False

    def stats(self) -> dict:
        return {**self.plausibility.stats(), "conflict_told_apart_checks": self.judge.told_apart_checks,
                "conflict_rivals_to_used_samples": self.judge.rivals}


def implausibility(prev: VehicleState, new: VehicleState) -> str | None:
    """Why `new` cannot follow `prev` (one reason), or None when it can."""
    dt = new.sim_time_s - prev.sim_time_s
    if not (dt >= 0.0 and dt <= PLAUSIBLE_MAX_DT_S):
        return "time"
    c0, s0, c1, s1 = math.cos(prev.yaw_rad), math.sin(prev.yaw_rad), math.cos(new.yaw_rad), math.sin(new.yaw_rad)
    vx_road = 0.5 * ((prev.vx_mps * c0 - prev.vy_mps * s0) + (new.vx_mps * c1 - new.vy_mps * s1))
    vy_road = 0.5 * ((prev.vx_mps * s0 + prev.vy_mps * c0) + (new.vx_mps * s1 + new.vy_mps * c1))
    tol = PLAUSIBLE_POSITION_M + PLAUSIBLE_POSITION_MPS * dt
    rebased = new.frame_seq != prev.frame_seq     # a track's re-base shifts the road frame (docs/can-contract.md §1.1)
    if not rebased and (abs(new.x_m - prev.x_m - vx_road * dt) > tol or abs(new.y_m - prev.y_m - vy_road * dt) > tol):
        return "position"
    dyaw = math.remainder(new.yaw_rad - prev.yaw_rad, math.tau)
    if abs(dyaw - 0.5 * (prev.yaw_rate_radps + new.yaw_rate_radps) * dt) > PLAUSIBLE_YAW_RAD + PLAUSIBLE_YAW_RADPS * dt:
        return "yaw"
    if abs(new.road_wheel_angle_rad - prev.road_wheel_angle_rad) > (ROAD_WHEEL_RATE_MAX_RADPS * dt * PLAUSIBLE_STEER_MARGIN
                                                                     + PLAUSIBLE_STEER_RAD):
        return "steer"
    return None


class PlausibilityFilter:
    """The last accepted state sample; `check` a new one against it. Counts rejections by reason."""

    def __init__(self):
        self.last = None                  # (state, receive time) of the last accepted sample
        self.rejected = Counter()
        self.reanchors = 0
        self._candidates = []             # rejected samples in a row that follow each other

    def check(self, state: VehicleState, now: float, conflict: bool = False) -> bool:
        if self.last is None or (now - self.last[1] > PLAUSIBLE_ANCHOR_GAP_S and not conflict):   # not anew on a forger
            self._accept(state, now)
            return True
        reason = implausibility(self.last[0], state)
        if reason is None:
            self._accept(state, now)
            return True
        self.rejected[reason] += 1
        if self._candidates and implausibility(self._candidates[-1], state) is not None:
            self._candidates = []
        self._candidates.append(state)
        if len(self._candidates) >= PLAUSIBLE_REANCHOR_SAMPLES and not conflict:
            self.reanchors += 1
            self._accept(state, now)
            return True
        return False

    def _accept(self, state, now):
        self.last = (state, now)
        self._candidates = []

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def stats(self) -> dict:
        return {"implausible": self.rejected_total, "by_reason": dict(self.rejected), "reanchors": self.reanchors}
