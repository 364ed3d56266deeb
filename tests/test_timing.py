"""Timing tests of the product: real-time runs of real processes (plant, ECU, recorder,
loopback bus server) with the real solver, asserting on the recorded trace.

Bounds, for a loaded 2-core CI machine (the plant, the ECU, the recorder and the bus
server share two cores with the test runner):
- mean command period within 1 % of 35 ms: the schedule is absolute (t0 + k * 35 ms), so
  the mean over ~150 periods only moves with the first and last frame's jitter;
- p99 |period - 35 ms| <= 10 ms: a command leaves at the send slot (tick + 1.6 ms) or, when
  the feedback is later, the moment it is done; on this 2-core VM a QP after 35 ms of other
  work has tails of several ms when other tenants are busy, and the loopback server's Python
  threads stamp the frames with their own jitter. Measured here before the RTI split and the
  speculative feedback: 2.3-4.8 ms on an idle machine, 5.1-8.8 ms with a QEMU guest busy on
  the other core; with them, `hil timing-bench` gives 0.2-0.9 ms on an idle machine. The
  figure itself is a benchmark (`hil timing-bench`, `hil demo --json`: period_ms_p99_dev),
  not this bound; a drifting or bursting scheduler fails the 1 % mean and the gap bounds instead;
- max gap <= 35 + 10 (send deadline) + 8 ms: a fallback command leaves at the send
  deadline instead of right after the solve, plus the same stamping noise.
"""

import csv

import can
import numpy as np
import pytest

from dbc import messages
from dbc.codec import load_contract
from dbc.limits import ECU_CYCLE_S, GATE_COMMAND_TIMEOUT_CYCLES
from ecu.runtime import STATE_HOLD_S
from tools.session import run_session

pytestmark = [pytest.mark.timing, pytest.mark.slow]

WARMUP_S = 0.5
PERIOD_MEAN_TOL = 0.01
PERIOD_P99_DEV_S = 0.010
MAX_GAP_S = ECU_CYCLE_S + 0.010 + 0.008


def _frames(trace):
    contract = load_contract()
    out, last = {}, {}
    for msg in can.LogReader(str(trace)):
        spec = contract.by_id.get(msg.arbitration_id)
        if spec is None:
            continue
        data = bytes(msg.data)
        if last.get(spec.name) == data:        # the second copy of a command (dbc.messages.COMMAND_COPIES)
            continue
        last[spec.name] = data
        out.setdefault(spec.name, []).append((msg.timestamp, contract.decode_raw(msg.arbitration_id, msg.data)))
    return out


def _command_times(frames, t_from=None, t_to=None):
    t = np.array([ts for ts, _ in frames["ECU_STEER_CMD"]])
    if t_from is not None:
        t = t[t >= t_from]
    if t_to is not None:
        t = t[t <= t_to]
    return t


@pytest.fixture(scope="module")
def nominal_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("nominal")
    return run_session("loopback", "nominal", "planar", out), _frames(out / "trace.log")


def test_nominal_command_rhythm_and_zero_deadline_misses(nominal_run):
    run, frames = nominal_run
    assert run["plant_returncode"] == 0, run["plant"]
    ecu = run["ecu"]
    assert ecu["deadline_misses"] == 0, ecu
    assert ecu["solver_failures"] == 0
    # the plant announced its end and the ECU stopped at the next tick, without a FAULT cycle
    assert ecu["scenario_ended"] is True and ecu["stop_reason"] is None
    assert ecu["fault_cycles"] == 0 and ecu["final_mode"] == "ACTIVE", ecu["mode_changes"][-3:]
    # only the ACTIVE part of the run: after warm-up, before the plant's last sample
    status = frames["ECU_STATUS"]
    active = [ts for ts, v in status if v["ecu_mode"] == messages.ECU_MODES.index("ACTIVE")]
    t = _command_times(frames, active[0] + WARMUP_S, active[-1])
    periods = np.diff(t)
    assert len(periods) > 120
    assert abs(periods.mean() - ECU_CYCLE_S) <= PERIOD_MEAN_TOL * ECU_CYCLE_S, periods.mean()
    assert np.percentile(np.abs(periods - ECU_CYCLE_S), 99) <= PERIOD_P99_DEV_S
    assert periods.max() <= MAX_GAP_S
    print(f"\nperiod mean {periods.mean()*1e3:.3f} ms, p99 dev {np.percentile(np.abs(periods-ECU_CYCLE_S),99)*1e3:.3f} ms, "
          f"max {periods.max()*1e3:.2f} ms; ECU: latency p99 {ecu['latency_ms_p99']} ms, solve p99 {ecu['solve_ms_p99']} ms")


def test_status_frames_carry_the_counters_every_cycle(nominal_run):
    run, frames = nominal_run
    ecu = run["ecu"]
    cycles = [v["ecu_cycle"] for _, v in frames["ECU_STATUS"]]
    assert np.all(np.diff(cycles) == 1), "one ECU_STATUS per cycle, none lost"
    assert len(frames["ECU_COUNTERS"]) == len(frames["ECU_STATUS"])
    last = frames["ECU_COUNTERS"][-1][1]
    assert last["deadline_miss_count"] == ecu["deadline_misses"]
    assert last["fallback_cycle_count"] == min(ecu["fallback_cycles"], 1023)


def test_injected_solver_delay_falls_back_on_rhythm_and_counts_each_miss(tmp_path):
    # 15 ms after the solve: past the 10 ms send deadline, done before the next tick
    injected = 8
    run = run_session("loopback", "nominal", "planar", tmp_path,
                      ecu_args=["--inject-delay-ms", "15", "--inject-delay-every", "12", "--inject-start", "30",
                                "--inject-count", str(injected)])
    ecu = run["ecu"]
    assert ecu["injected_delays"] == injected
    assert ecu["deadline_misses"] == injected
    assert ecu["fallback_cycles"] >= injected
    frames = _frames(tmp_path / "trace.log")
    status = frames["ECU_STATUS"]
    fallback = [ts for ts, v in status if v["ecu_mode"] == messages.ECU_MODES.index("FALLBACK")]
    assert len(fallback) >= injected
    # while the plant runs: ACTIVE and FALLBACK cycles (not INIT before it, not FAULT after it)
    running = [ts for ts, v in status if v["ecu_mode"] in (messages.ECU_MODES.index("ACTIVE"), messages.ECU_MODES.index("FALLBACK"))]
    t = _command_times(frames, running[0] + WARMUP_S, running[-1])
    periods = np.diff(t)
    assert abs(periods.mean() - ECU_CYCLE_S) <= PERIOD_MEAN_TOL * ECU_CYCLE_S
    assert periods.max() <= MAX_GAP_S, "a fallback command left late"
    assert periods.min() >= ECU_CYCLE_S - 0.010 - 0.008, "two commands in one cycle (burst)"


def test_plant_silence_gives_fault_within_three_cycles_then_recovery(tmp_path):
    """Inputs 30-70 ms old are bridged by the plan (ecu.runtime.STATE_HOLD_S), older is FAULT: the first
    tick more than 70 ms after the last sample, at most 70 + 35 ms after it."""
    silence_at, silence_for = 3.0, 0.6
    run = run_session("loopback", "nominal", "planar", tmp_path,
                      plant_args=["--silence-at", str(silence_at), "--silence-for", str(silence_for)])
    frames = _frames(tmp_path / "trace.log")
    state_t = np.array([ts for ts, _ in frames["VEH_TIME"]])
    gaps = np.diff(state_t)
    i = int(np.argmax(gaps))
    assert gaps[i] > silence_for * 0.8, "the plant did go silent"
    last_state, resumed = state_t[i], state_t[i + 1]
    fault = messages.ECU_MODES.index("FAULT")
    status = [(ts, v) for ts, v in frames["ECU_STATUS"]]
    fault_t = [ts for ts, v in status if v["ecu_mode"] == fault and last_state < ts < resumed]
    assert fault_t, "ECU never reported FAULT while the plant was silent"
    assert fault_t[0] - last_state <= STATE_HOLD_S + ECU_CYCLE_S + 0.010, fault_t[0] - last_state
    # safe commands while in FAULT: steering held, brakes never rising
    cmds = [(ts, v) for ts, v in frames["ECU_STEER_CMD"] if fault_t[0] <= ts <= fault_t[-1]]
    brakes = [(ts, v) for ts, v in frames["ECU_BRAKE_CMD"] if fault_t[0] <= ts <= fault_t[-1]]
    assert len(cmds) >= 10
    angles = [v["road_wheel_angle_cmd"] for _, v in cmds]
    assert max(angles) - min(angles) < 1e-4
    for w in ("fl", "fr", "rl", "rr"):
        series = np.array([v[f"brake_torque_cmd_{w}"] for _, v in brakes])
        assert np.all(np.diff(series) <= 1e-6)
    active = messages.ECU_MODES.index("ACTIVE")
    assert any(v["ecu_mode"] == active for ts, v in status if ts > resumed), "no recovery to ACTIVE"
    assert run["ecu"]["stale_input_cycles"] >= int(silence_for / ECU_CYCLE_S) - 2


def test_killed_ecu_makes_the_plant_gate_release_the_brakes(tmp_path):
    # pre-braking (1-3 s of the scenario): the ECU holds brake torque when it dies, 2 s into the
    # scenario; timed from its start, not the plant's, since the ECU takes 1.4-3.3 s to start
    # on a loaded machine, and a kill before the pre-braking tested nothing
    run = run_session("loopback", "prebrake", "planar", tmp_path, kill_ecu_at_s=2.0, from_scenario_start=True)
    plant = run["plant"]
    assert plant["gate"]["timeouts"] >= 1
    with open(tmp_path / "truth.csv") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["time_s"]) for r in rows])
    applied = np.array([[float(r[f"brake_cmd_{w}_nm"]) for w in ("fl", "fr", "rl", "rr")] for r in rows]).sum(axis=1)
    frames = _frames(tmp_path / "trace.log")
    # the last command the plant got, mapped to simulation time through the state frames around it
    last_cmd_wall = frames["ECU_STEER_CMD"][-1][0]
    state = [(ts, v["plant_step"] * v["plant_dt"]) for ts, v in frames["VEH_TIME"]]
    sim_at_last = min(state, key=lambda s: abs(s[0] - last_cmd_wall))[1]
    at_kill = applied[np.searchsorted(t, sim_at_last)]
    assert at_kill > 100.0, "brakes were applied when the ECU died"
    release_window = (GATE_COMMAND_TIMEOUT_CYCLES + 1) * ECU_CYCLE_S
    later = applied[(t > sim_at_last + release_window) & (t < sim_at_last + release_window + 0.02)]
    assert later.max() < at_kill, "release had not started within 3 cycles"
    assert applied[-1] == 0.0
