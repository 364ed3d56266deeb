"""Unit tests of the runtime's pieces: cycle clock, plant safety gate, fault injection."""

import pytest

from dbc.limits import (
    BRAKE_TORQUE_RATE_MAX_FRONT_NMPS,
    ECU_CYCLE_S,
    GATE_COMMAND_TIMEOUT_CYCLES,
    ROAD_WHEEL_ANGLE_MAX_RAD,
    ROAD_WHEEL_RATE_MAX_RADPS,
)
from dbc.messages import Command
from ecu.scheduler import CycleClock
from ecu.worker import Injection
from plant.gate import SafetyGate


class FakeClock:
    """Monotonic clock that advances by itself when read (a busy spin moves time on)."""
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        self.t += 1e-5
        return self.t


def test_cycle_clock_ticks_on_absolute_deadlines_and_skips_missed_slots(monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr("ecu.scheduler.time.sleep", lambda s: setattr(clock, "t", clock.t + s))
    cc = CycleClock(0.035, clock=clock)
    cc.start(100.0)
    ticks = [cc.wait_next() for _ in range(3)]
    assert [t.k for t in ticks] == [0, 1, 2]
    assert [round(t.tick_s, 9) for t in ticks] == [100.0, 100.035, 100.07]
    assert all(0 <= t.lateness_s < 1e-3 for t in ticks)
    clock.t = 100.07 + 0.035 * 3.5           # a stall: we wake in the middle of slot 5
    tick = cc.wait_next()
    assert tick.skipped == 2 and tick.k == 5  # slots 3 and 4 are gone: counted, never run in a burst
    assert tick.tick_s == pytest.approx(100.0 + 5 * 0.035)
    assert tick.lateness_s == pytest.approx(0.0175, abs=1e-4)   # slot 5 starts late (an overrun)
    assert cc.wait_next().k == 6


def _cmd(k, angle=0.0, brakes=(0.0, 0.0, 0.0, 0.0)):
    return Command(k, angle, brakes)


def test_gate_applies_valid_commands_and_rejects_limit_violations():
    gate = SafetyGate()
    assert gate.offer(_cmd(0, 0.01, (100.0, 100.0, 50.0, 50.0)), now_s=0.0)
    assert gate.angle_rad == 0.01 and gate.brake_nm == [100.0, 100.0, 50.0, 50.0]
    assert not gate.offer(_cmd(1, ROAD_WHEEL_ANGLE_MAX_RAD + 0.05), now_s=0.035)
    assert gate.rejected["angle_limit"] == 1
    step = ROAD_WHEEL_RATE_MAX_RADPS * ECU_CYCLE_S
    assert not gate.offer(_cmd(2, 0.01 + 2.6 * step), now_s=0.07)      # 2 cycles: at most 2 x 1.25 steps
    assert gate.rejected["angle_rate"] == 1
    assert gate.offer(_cmd(3, 0.01 + 0.9 * step * 2), now_s=0.105)     # two cycles since the last accepted one
    jump = 100.0 + 2 * BRAKE_TORQUE_RATE_MAX_FRONT_NMPS * ECU_CYCLE_S
    assert not gate.offer(_cmd(4, gate.angle_rad, (jump, 100.0, 50.0, 50.0)), now_s=0.14)
    assert gate.rejected["brake_rate"] == 1
    assert gate.offer(_cmd(5, gate.angle_rad, (0.0, 0.0, 0.0, 0.0)), now_s=0.175)   # releasing is always allowed
    assert not gate.offer(_cmd(5, gate.angle_rad), now_s=0.21)                      # the same cycle again
    assert gate.rejected["out_of_order"] == 1
    assert not gate.offer(_cmd(6, gate.angle_rad), now_s=1.0, received_at_s=0.5)    # too old when it got here
    assert gate.rejected["stale"] == 1


def test_gate_releases_brakes_with_a_ramp_and_holds_steering_after_the_timeout():
    gate = SafetyGate()
    t = 0.0
    brakes = [0.0, 0.0, 0.0, 0.0]
    for k in range(20):                                  # ramp up within the rate limit
        brakes = [min(b + 200.0, 1500.0) for b in brakes]
        assert gate.offer(_cmd(k, 0.02, tuple(brakes)), now_s=t)
        t += ECU_CYCLE_S
        gate.tick(t, ECU_CYCLE_S)
    held = list(gate.brake_nm)
    timeout = GATE_COMMAND_TIMEOUT_CYCLES * ECU_CYCLE_S
    gate.tick(t - ECU_CYCLE_S + timeout * 0.99, 0.002)
    assert gate.brake_nm == held and not gate.released   # within 3 cycles: still applied
    release_t = t - ECU_CYCLE_S + timeout + 0.002
    gate.tick(release_t, 0.002)
    assert gate.released and gate.timeouts == 1
    assert all(b < h for b, h in zip(gate.brake_nm, held))
    for i in range(200):
        gate.tick(release_t + 0.002 * (i + 1), 0.002)
    assert gate.brake_nm == [0.0, 0.0, 0.0, 0.0]
    assert gate.angle_rad == 0.02                        # steering holds
    assert not gate.offer(_cmd(99, 0.02, (1500.0, 0.0, 0.0, 0.0)), now_s=2.0)  # must ramp up again
    assert gate.offer(_cmd(100, 0.02, (200.0, 0.0, 0.0, 0.0)), now_s=2.035)


def test_injection_schedule():
    inj = Injection(delay_s=0.015, delay_every=10, start=30, count=3)
    due = [k for k in range(200) if inj._due(k, inj.delay_every, inj.delays_done) and not setattr(
        inj, "delays_done", inj.delays_done + 1)]
    assert due == [30, 40, 50]


def test_speculation_reruns_on_each_snapshot_that_comes_in_before_the_stop(monkeypatch):
    """RealTimeRunner.speculate_until: one speculation on the latest snapshot, one more on each
    newer snapshot until the stop time, none after a refused (stale, reset) state. Stand-ins
    for the inputs and the worker: what is tested is the loop's policy."""
    from types import SimpleNamespace

    import numpy as np

    from ecu.runners import RealTimeRunner
    from ecu.runtime import EcuRuntime

    class Inputs:
        def __init__(self, arrivals):
            self.arrivals = list(arrivals)      # (state, scenario) per new snapshot, then timeouts
            self.snapshots = 0

        def latest(self):
            return S["s0"], 0.0, "sc"

        def wait_new_state(self, seen, timeout_s):
            assert timeout_s > 0
            if not self.arrivals:
                return None, seen, "sc"
            self.snapshots += 1
            state, scenario = self.arrivals.pop(0)
            return state, self.snapshots, scenario

    class Worker:
        def __init__(self):
            self.calls = []

        def speculate(self, state, scenario, issued):
            self.calls.append((state.name, scenario, tuple(issued)))

    S = {n: SimpleNamespace(name=n, brake_torque_nm=(1.0, 2.0, 0.0, 0.0)) for n in ("s0", "s1", "s2")}
    rt = EcuRuntime.__new__(EcuRuntime)
    runner = RealTimeRunner(rt)
    rt.sent_brake, rt.need_reset = np.array([1.0, 2.0, 0.0, 0.0]), False
    rt.inputs, rt.worker = Inputs([(S["s1"], "sc"), (S["s2"], "sc")]), Worker()
    runner.speculate_until(float("inf"))
    assert [c[0] for c in rt.worker.calls] == ["s0", "s1", "s2"]
    assert all(c[2] == (1.0, 2.0, 0.0, 0.0) for c in rt.worker.calls)
    rt.worker, rt.inputs = Worker(), Inputs([(S["s1"], "sc")])
    runner.speculate_until(0.0)                   # the stop time has passed: the latest snapshot only
    assert [c[0] for c in rt.worker.calls] == ["s0"]
    rt.worker, rt.inputs, rt.need_reset = Worker(), Inputs([(S["s1"], "sc")]), True
    runner.speculate_until(float("inf"))          # a reset is due: the tick prepares afresh, nothing ahead
    assert rt.worker.calls == []
    # the gate released the brakes (lost commands): the applied torques are far below the sent ones,
    # so the rate limits start from VEH_BRAKE; a small gap (actuator lag) leaves the sent ones
    rt.worker, rt.need_reset = Worker(), False
    rt.sent_brake = np.array([3000.0, 3000.0, 900.0, 900.0])
    released = SimpleNamespace(name="r", brake_torque_nm=(100.0, 2500.0, 0.0, 850.0))
    rt.inputs = Inputs([(released, "sc")])
    runner.speculate_until(float("inf"))
    assert rt.worker.calls[0][2] == (1.0, 2.0, 0.0, 0.0)      # s0: its applied torques are far below the sent ones too
    assert rt.worker.calls[1][2] == (100.0, 2500.0, 0.0, 850.0)


def test_gate_rates_use_reception_times_not_the_cycle_number_in_the_frame():
    gate = SafetyGate()
    assert gate.offer(_cmd(0, 0.0, (44.0, 0.0, 0.0, 0.0)), now_s=0.0)
    # a frame that claims to be 20 cycles later, 28 ms after the last one: the rate allows 28 ms, not 105
    allowed_28ms = 44.0 + BRAKE_TORQUE_RATE_MAX_FRONT_NMPS * 0.028 * 1.25 + 5.0
    assert not gate.offer(_cmd(20, 0.0, (allowed_28ms + 20.0, 0.0, 0.0, 0.0)), now_s=0.028)
    assert gate.rejected["brake_rate"] == 1
    assert gate.offer(_cmd(21, 0.0, (allowed_28ms - 20.0, 0.0, 0.0, 0.0)), now_s=0.028)


def test_a_forward_jump_never_locks_out_the_real_sender():
    gate = SafetyGate()
    t = 0.0
    for k in range(5):
        assert gate.offer(_cmd(k), now_s=t)
        t += ECU_CYCLE_S
    assert gate.offer(_cmd(30), now_s=t - 0.01)          # one stray frame jumps the cycle ahead
    refused = 0
    for k in range(5, 12):                               # the real ECU goes on from cycle 5
        if not gate.offer(_cmd(k), now_s=t):
            refused += 1
        t += ECU_CYCLE_S
    assert refused == 2 and gate.resyncs == 1            # its third consistent frame is followed
    assert gate.rejected["out_of_order"] == 2 and gate.accepted == 5 + 1 + 5
    # frames that do not follow each other never make a stream
    gate2 = SafetyGate()
    assert gate2.offer(_cmd(100), now_s=0.0)
    assert not any(gate2.offer(_cmd(k), now_s=0.035 * (i + 1)) for i, k in enumerate((50, 60, 70, 80)))
    assert gate2.resyncs == 0


def test_after_a_release_commands_may_start_from_the_applied_brakes_not_from_zero():
    from dbc.limits import BRAKE_REMEET_GAP_NM
    gate = SafetyGate()
    brakes = (0.0, 0.0, 0.0, 0.0)
    t = 0.0
    for k in range(10):
        brakes = tuple(min(b + 150.0, 1400.0) for b in brakes)
        assert gate.offer(_cmd(k, 0.0, brakes), now_s=t)
        gate.note_applied(tuple(b - 200.0 for b in brakes))          # the actuator lags the command
        t += ECU_CYCLE_S
    gate.tick(t + 0.2, 0.2)                                          # commands lost: released, ramped to 0
    assert gate.released and gate.brake_nm == [0.0] * 4 and gate.release_times_s == [pytest.approx(t + 0.2)]
    applied = 1300.0
    for _ in range(8):
        gate.note_applied((applied,) * 4)                            # VEH_BRAKE as the ECU saw it just now
    # an ECU that steps on from what it saw applied is accepted ...
    assert gate.offer(_cmd(20, 0.0, (applied + 200.0,) * 4), now_s=t + 0.25)
    gate.tick(t + 0.6, 0.35)
    assert gate.released and gate.brake_nm == [0.0] * 4
    # ... but never more than the re-meet gap plus one cycle's rate above it
    limit = applied + BRAKE_REMEET_GAP_NM + BRAKE_TORQUE_RATE_MAX_FRONT_NMPS * ECU_CYCLE_S * 1.25 + 5.0
    assert not gate.offer(_cmd(40, 0.0, (limit + 10.0, 0.0, 0.0, 0.0)), now_s=t + 0.65)
    gate.release(t + 0.7)
    assert gate.timeouts == 2                                        # release() counts once per release


def test_a_receive_thread_that_dies_is_reported_and_turns_the_ecu_to_fault(capsys):
    import time as _time

    from ecu.inputs import InputMonitor
    from ecu.runtime import EcuRuntime

    class DyingBus:                                       # stands in for a bus whose recv raises
        def recv(self, timeout):
            raise OSError("socket gone")

    monitor = InputMonitor(DyingBus())
    monitor.start()
    deadline = _time.monotonic() + 2
    while monitor.error is None and _time.monotonic() < deadline:
        _time.sleep(0.01)
    assert monitor.error == "receive thread died: OSError: socket gone"
    assert "ecu: receive thread died" in capsys.readouterr().err
    state, seen, _ = monitor.wait_new_state(0, 5.0)       # a waiting lockstep cycle is not left hanging
    assert state is None
    rt = EcuRuntime.__new__(EcuRuntime)
    rt.bus, rt.inputs = DyingBus(), monitor
    assert rt._bus_fault() == monitor.error


class _RecordingBus:
    def __init__(self):
        self.sent = []

    def send(self, frame):
        self.sent.append((frame, __import__("time").monotonic()))


def test_the_solver_thread_sends_through_an_open_slot_at_its_instant_and_never_after_it_closed():
    import time as _time

    from ecu.output import FrameWriter, OutputSlot

    bus = _RecordingBus()
    slot = OutputSlot(FrameWriter(bus), lambda k, angle, brake: [("cmd", k, angle, tuple(brake))])
    at = _time.monotonic() + 0.02
    slot.open(7, at)
    assert slot.deliver(6, 0.1, (0.0,) * 4) is None          # an older job's command: not this cycle's
    sent = slot.deliver(7, 0.1, (1.0, 2.0, 3.0, 4.0))
    assert sent >= at and bus.sent[0][0] == ("cmd", 7, 0.1, (1.0, 2.0, 3.0, 4.0)) and bus.sent[0][1] >= at
    assert slot.close(7) is True                             # the solver thread took it
    assert slot.deliver(7, 0.1, (0.0,) * 4) is None          # once per cycle
    slot.open(8, _time.monotonic())
    assert slot.close(8) is False                            # deadline: nothing from the solver thread
    assert slot.deliver(8, 0.1, (0.0,) * 4) is None and len(bus.sent) == 1    # too late: dropped


def test_closing_the_slot_does_not_wait_for_a_command_waiting_for_its_instant():
    """The lock guards the slot's fields only: while the solver thread waits for the send
    instant, the scheduler's close() returns at once (and learns the command is taken)."""
    import threading
    import time as _time

    from ecu.output import FrameWriter, OutputSlot

    bus = _RecordingBus()
    slot = OutputSlot(FrameWriter(bus), lambda k, angle, brake: [k])
    slot.open(1, _time.monotonic() + 0.3)
    worker = threading.Thread(target=slot.deliver, args=(1, 0.0, (0.0,) * 4))
    worker.start()
    while slot._taken != 1:
        _time.sleep(0.001)
    t = _time.monotonic()
    assert slot.close(1) is True
    assert _time.monotonic() - t < 0.05 and bus.sent == []   # closed while the command still waits
    worker.join()
    assert [f for f, _ in bus.sent] == [1]


def test_solver_statuses_map_onto_the_bus_value_table_in_one_place():
    from dbc.messages import BusSolverStatus
    from ecu.controller import STATUS_TEXT, SolveStatus

    assert SolveStatus.of(0, 0) is SolveStatus.OK and SolveStatus.of(1, 0) is SolveStatus.SOLVER_ERROR
    assert SolveStatus.of(0, 1) is SolveStatus.QP_MAX_ITER and SolveStatus.of(1, 3) is SolveStatus.QP_NAN
    assert SolveStatus.of(0, 99) is SolveStatus.SOLVER_ERROR          # a status HPIPM may add later
    assert {s: s.bus_status for s in SolveStatus} == {
        SolveStatus.OK: BusSolverStatus.OK, SolveStatus.QP_MAX_ITER: BusSolverStatus.MAX_ITER,
        SolveStatus.QP_MIN_STEP: BusSolverStatus.QP_FAIL, SolveStatus.QP_NAN: BusSolverStatus.NON_FINITE,
        SolveStatus.QP_INCONSISTENT_EQ: BusSolverStatus.QP_FAIL, SolveStatus.SOLVER_ERROR: BusSolverStatus.QP_FAIL,
        SolveStatus.NON_FINITE_PLAN: BusSolverStatus.NON_FINITE}
    assert set(STATUS_TEXT) == set(SolveStatus)


def test_the_ecu_holds_on_its_plan_under_a_conflict_or_a_few_lost_samples_then_faults():
    """EcuRuntime._degraded (issues #11, #12): a conflict on the state stream holds the plan up to
    CONFLICT_FAULT_S, then FAULT with the cause; inputs past the stale limit are bridged up to
    STATE_HOLD_S; nothing is held before the first valid inputs, without a plan, after FAULT
    (a reset is due), in lockstep, or with the bus down."""
    import numpy as np

    from dbc.integrity import CONFLICT_FAULT_S
    from ecu.runtime import STATE_HOLD_S, STATE_STALE_S, EcuRuntime

    class Inputs:
        conflict_s = None

        def clock(self):
            return 10.0

        def conflict(self, now):
            assert now == 10.0
            return None if self.conflict_s is None else (self.conflict_s, "conflicting VEH_POSE stream (two senders)")

    rt = EcuRuntime.__new__(EcuRuntime)
    rt.inputs, rt.had_valid_inputs, rt.plan, rt.lockstep, rt.need_reset, rt.time_dilation = Inputs(), True, np.zeros((30, 5)), False, False, 1.0
    assert rt._degraded(True, 0.005, None) == (None, None)
    assert rt._degraded(False, STATE_STALE_S + 0.001, None) == ("stale", None)
    assert rt._degraded(False, STATE_HOLD_S, None) == ("stale", None)
    assert rt._degraded(False, STATE_HOLD_S + 0.001, None) == (None, None)          # then FAULT (stale)
    rt.inputs.conflict_s = 0.1
    assert rt._degraded(True, 0.005, None) == ("conflict", None)                     # fresh, but a second sender
    rt.inputs.conflict_s = CONFLICT_FAULT_S + 0.01
    hold, cause = rt._degraded(True, 0.005, None)
    assert hold is None and cause.startswith("conflicting VEH_POSE stream") and f"{CONFLICT_FAULT_S:.2f} s" in cause
    rt.inputs.conflict_s = None
    for attr, value in (("need_reset", True), ("lockstep", True), ("plan", None), ("had_valid_inputs", False)):
        saved = getattr(rt, attr)
        setattr(rt, attr, value)
        assert rt._degraded(False, STATE_STALE_S + 0.001, None)[0] is None, attr
        setattr(rt, attr, saved)
    assert rt._degraded(False, STATE_STALE_S + 0.001, "bus down (closed)") == (None, None)


def _straight_state(k, x):
    """The state sample of plant step 10 k: straight ahead at 25 m/s, at x (a forger's is elsewhere)."""
    from dbc.contract import VehicleState
    return VehicleState(plant_step=10 * k, sim_time_s=0.01 * k, vx_mps=25.0, vy_mps=0.0, yaw_rate_radps=0.0, yaw_rad=0.0,
                        x_m=x, y_m=0.0, road_wheel_angle_rad=0.0, brake_torque_nm=(0.0,) * 4,
                        wheel_speed_radps=(80.0,) * 4, ax_mps2=0.0, ay_mps2=0.0, drive_torque_nm=0.0)


def test_the_input_monitor_refuses_an_implausible_sample_and_reports_a_conflict():

    from dbc import messages
    from dbc.codec import Packer
    state = _straight_state

    packer, now = Packer(), [0.0]
    frames = []
    for k in range(6):                                                  # genuine 0..5, then a 30 m jump at 6
        frames += [(0.01 * k, f) for f in messages.state_frames(packer, state(k, 0.25 * k), 1e-3, k)]
    frames += [(0.06, f) for f in messages.state_frames(packer, state(6, 0.25 * 6 - 30.0), 1e-3, 6)]
    frames += [(0.061, f) for f in messages.state_frames(packer, state(6, 0.25 * 6), 1e-3, 6)]   # same counter, other bytes

    monitor = _monitor_fed(frames, now)
    stats = monitor.assembly_stats()
    assert monitor.snapshots == 6 and monitor.state.x_m == pytest.approx(1.25, abs=0.01)     # the jump not used
    assert stats["implausible"] == 1 and stats["by_reason"] == {"position": 1}
    assert monitor.receiver.rejected["conflict"] >= 1
    assert monitor.conflict(0.07) is not None and monitor.conflict(0.07 + 0.3) is None


def test_the_input_monitor_keeps_the_genuine_samples_under_a_conflict_it_tells_apart_by_plausibility():
    """A forger 30 m back: its frames early (refused by the rhythm) or, when it was late itself, slipping
    in first (the genuine frame then conflicts). Its samples are refused as implausible while the
    conflict is active, so the conflict is told apart (dbc.integrity.ConflictJudge): conflict() reports
    none, and the genuine samples that follow the chain are the snapshot."""

    from dbc import messages
    from dbc.codec import Packer
    state = _straight_state

    packer, now = Packer(), [0.0]
    frames = []
    for k in range(12):
        t = 0.01 * k
        if k in (6, 9):                                               # the forger slipped in: 1 ms before the slot
            frames += [(t - 0.001, f) for f in messages.state_frames(packer, state(k, 0.25 * k - 30.0), 1e-3, k)]
        frames += [(t, f) for f in messages.state_frames(packer, state(k, 0.25 * k), 1e-3, k)]
        if k >= 6:                                                    # ... else right after the genuine frame: early
            frames += [(t + 0.001, f) for f in messages.state_frames(packer, state(k + 1, 0.25 * k - 30.0), 1e-3, k + 1)]

    monitor = _monitor_fed(frames, now)
    rx = monitor.receiver
    assert rx.rejected["conflict"] >= 2 and rx.rejected["early"] >= 6 * 4      # both kinds of the forger's frames
    assert monitor.assembly_stats()["implausible"] == 2                       # the two slipped samples, not used
    assert monitor.state.x_m == pytest.approx(0.25 * 11, abs=0.01) and monitor.snapshots == 10
    assert rx.conflict(0.115, messages.STATE_MESSAGES) is not None             # a conflict, and yet ...
    assert monitor.conflict(0.115) is None                                     # ... told apart: the ECU solves on


def _monitor_fed(frames, now):
    """An InputMonitor fed `frames` [(time, frame)] by a stand-in bus (a unit test), its clock the
    time of the frame last handed over (`now[0]`); stopped once every frame is read."""
    import time as _time

    from ecu.inputs import InputMonitor

    class Bus:
        def recv(self, timeout):
            if not frames:
                _time.sleep(0.01)
                return None
            now[0], f = frames.pop(0)
            return f

    monitor = InputMonitor(Bus(), clock=lambda: now[0])
    monitor.start()
    deadline = _time.monotonic() + 2
    while frames and _time.monotonic() < deadline:
        _time.sleep(0.01)
    _time.sleep(0.05)
    monitor.stop()
    return monitor
