"""Decoding a trace for `hil analyze`: every frame through the receive checks the ECU and the
plant use (dbc.codec.Receiver, the frame timestamps as the clock); state samples, scenario
announcements and command pairs assembled as dbc.messages does for both processes. The receive
checks include the rhythm rule of real-time receivers (dbc.integrity.Rhythm), off when the trace
turns out to be of a lockstep run (_LockstepProbe)."""

from dataclasses import dataclass, field

import numpy as np

from dbc.codec import Receiver
from dbc.contract import ScenarioInfo, VehicleState
from dbc.integrity import SUSTAINED_GAP_PERIODS, StateGuard, sustained_s
from dbc.messages import COMMAND_MESSAGES, STATE_MESSAGES, Command, command_assembler, scenario_assembler, state_assembler
from tools.dbc_report import frame_bits_worst_case


@dataclass
class DecodedTrace:
    """What the trace holds, on bus time relative to its first frame (t0, an absolute timestamp)."""
    t0: float | None = 0.0
    frames: int = 0                                                     # frames read
    frame_times: dict[str, list[float]] = field(default_factory=dict)   # per DBC message, every frame on the wire
    accepted_times: dict[str, list[float]] = field(default_factory=dict)  # ... only those that passed the checks
    unknown_times: list[float] = field(default_factory=list)            # frames of no DBC message
    frame_bits: float = 0.0                                             # worst-case stuffed bits of all frames
    t_first: float | None = None
    t_last: float | None = None
    states: list[tuple[float, VehicleState]] = field(default_factory=list)     # complete VEH_* samples
    scenarios: list[tuple[float, ScenarioInfo]] = field(default_factory=list)  # complete SCN_* announcements
    commands: list[tuple[float, Command]] = field(default_factory=list)        # complete command pairs
    status: list[tuple[float, dict]] = field(default_factory=list)             # ECU_STATUS values
    counters: list[tuple[float, dict]] = field(default_factory=list)           # ECU_COUNTERS values
    timing: list[tuple[float, dict]] = field(default_factory=list)             # ECU_TIMING values
    ecu_ref: list[tuple[float, dict]] = field(default_factory=list)            # ECU_REF values
    receiver: dict = field(default_factory=dict)                               # Receiver.stats()
    conflict_longest_s: float = 0.0                                            # longest conflict episode
    conflict_episodes: int = 0
    state_conflict_unresolved_s: float = 0.0   # longest state conflict plausibility did not tell apart
    command_payload_conflict_s: float = 0.0    # longest sustained run of two commands with one counter (the gate cannot tell)
    state_lost_contested_s: float = 0.0        # longest time without a usable state sample under a conflict or intruder
    plausibility: dict = field(default_factory=dict)                           # PlausibilityFilter.stats()

    @property
    def duration_s(self) -> float:
        return (self.t_last or 0.0) - (self.t_first or 0.0)


REALTIME_SAMPLE_S = 0.025     # consecutive VEH_TIME samples at most this far apart in plant time: real time (10 ms,
                              # or 20-20 ms with a lost one); lockstep publishes one per ECU cycle (35 ms)


class _LockstepProbe:
    """In the one pass: the first VEH_TIME sample that moves on tells a real-time trace from a lockstep
    one, before its frame is checked; lockstep puts the receiver in its lockstep mode (no rhythm rule,
    dbc.integrity.Rhythm: a lockstep sender runs as fast as its peer lets it; late command copies are copies)."""

    def __init__(self, contract):
        self.contract, self.frame_id = contract, contract.spec("VEH_TIME").frame_id
        self.last_step, self.realtime = None, None

    def see(self, msg, receiver) -> None:
        if self.realtime is not None or msg.arbitration_id != self.frame_id or len(msg.data or b"") != 8:
            return
        values = self.contract.decode_raw(self.frame_id, bytes(msg.data))
        step = values["plant_step"]
        if self.last_step is not None and step > self.last_step:
            self.realtime = (step - self.last_step) * values["plant_dt"] <= REALTIME_SAMPLE_S
            if not self.realtime:
                receiver.lockstep_mode()
        self.last_step = step


def decode(frames, contract) -> DecodedTrace:
    """Validate and decode every frame, in one pass over any iterable (reading.iter_trace streams
    a file); assemble state samples, scenario and commands. Times are relative to the first
    frame with a timestamp."""
    guard = StateGuard()                         # as the ECU does: an implausible state sample is not used
    command_conflicts = {name: [] for name in COMMAND_MESSAGES}     # times of the payload conflicts on each

    def on_payload_conflict(name, counter, t):
        guard.judge.rival(name, counter, t)
        if name in command_conflicts:
            command_conflicts[name].append(t)
    receiver = Receiver(contract, clock=lambda: 0.0, rhythm=STATE_MESSAGES + COMMAND_MESSAGES,
                        on_payload_conflict=on_payload_conflict)
    probe = _LockstepProbe(contract)
    states, scenarios, commands = state_assembler(), scenario_assembler(), command_assembler()
    out = DecodedTrace(t0=None)
    by_id = contract.by_id
    for msg in frames:
        out.frames += 1
        if out.t0 is None and msg.timestamp is not None:
            out.t0 = msg.timestamp
        t = (msg.timestamp or 0.0) - (out.t0 or 0.0)
        out.t_first = t if out.t_first is None else min(out.t_first, t)
        out.t_last = t if out.t_last is None else max(out.t_last, t)
        if not msg.is_error_frame:
            out.frame_bits += frame_bits_worst_case(len(msg.data or b""), msg.is_extended_id)
        spec = by_id.get(msg.arbitration_id)
        if spec is not None and not msg.is_extended_id and not msg.is_error_frame and not msg.is_remote_frame:
            out.frame_times.setdefault(spec.name, []).append(t)
        else:
            out.unknown_times.append(t)
        probe.see(msg, receiver)
        accepted = receiver.feed(msg, now=t)
        if accepted is None:
            continue
        name, values, counter = accepted
        out.accepted_times.setdefault(name, []).append(t)
        if name in STATE_MESSAGES:
            guard.frame(name, counter)
        sample = states.feed(name, values, counter)
        conflict = receiver.conflict(t, STATE_MESSAGES)
        contested = conflict is not None or receiver.intruders.active(t, STATE_MESSAGES) is not None
        if contested and out.states:          # the genuine stream lost under the attack (the ECU: stale, FAULT)
            out.state_lost_contested_s = max(out.state_lost_contested_s, t - out.states[-1][0])
        if sample is not None and guard.sample(sample, t, contested):    # told apart as the ECU judges it
            out.states.append((t, sample))
        guard.judge.unresolved(conflict, t)
        info = scenarios.feed(name, values, counter)
        if info is not None:
            out.scenarios.append((t, info))
        cmd = commands.feed(name, values, counter)
        if cmd is not None:
            out.commands.append((t, cmd))
        if name == "ECU_STATUS":
            out.status.append((t, values))
        elif name == "ECU_COUNTERS":
            out.counters.append((t, values))
        elif name == "ECU_TIMING":
            out.timing.append((t, values))
        elif name == "ECU_REF":
            out.ecu_ref.append((t, values))
    out.t0 = out.t0 or 0.0
    out.receiver = receiver.stats()
    out.conflict_longest_s, out.conflict_episodes = receiver.conflicts.longest_s, receiver.conflicts.episodes
    out.state_conflict_unresolved_s = guard.judge.unresolved_longest_s
    out.command_payload_conflict_s = max(sustained_s(times, SUSTAINED_GAP_PERIODS * contract.spec(name).cycle_time_s)
                                         for name, times in command_conflicts.items())
    out.plausibility = guard.plausibility.stats()
    return out


def state_arrays(decoded) -> dict | None:
    """Arrays of the state samples, one per plant step, sorted by simulation time."""
    samples = decoded.states
    if not samples:
        return None
    seen, rows = set(), []
    for t, s in samples:
        if s.plant_step in seen:
            continue
        seen.add(s.plant_step)
        rows.append((t, s))
    rows.sort(key=lambda r: r[1].sim_time_s)
    s = [r[1] for r in rows]
    a = {"t_bus": np.array([r[0] for r in rows]), "t": np.array([v.sim_time_s for v in s])}
    for key in ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "road_wheel_angle_rad", "ax_mps2",
                "ay_mps2", "drive_torque_nm"):
        a[key] = np.array([getattr(v, key) for v in s], dtype=float)
    a["brake_torque_nm"] = np.array([v.brake_torque_nm for v in s], dtype=float).reshape(-1, 4)
    a["wheel_speed_radps"] = np.array([v.wheel_speed_radps for v in s], dtype=float).reshape(-1, 4)
    a["yaw_rad"] = np.unwrap(a["yaw_rad"])
    a["frame_seq"] = np.array([v.frame_seq for v in s], dtype=int)   # the local road frame (a track re-bases it)
    return a


def bus_to_sim(st, t_bus):
    """Map bus times to simulation time through the state samples (monotone in both)."""
    order = np.argsort(st["t_bus"])
    return np.interp(t_bus, st["t_bus"][order], st["t"][order])
