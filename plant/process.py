"""`plant run`: the vehicle simulator as its own process on the bus.

Real time: fixed-step integration against the monotonic clock in 2 ms ticks, state
frames every 10 ms (their DBC cycle), the scenario every 100 ms, overruns counted.
Lockstep: one ECU cycle (35 ms of simulation) per valid command, state published once
per cycle; deterministic and as fast as the CPU allows. Same frames on the same bus.
Commands pass the SafetyGate before they reach the actuators.

A lost command frame does not void the cycle (dbc.messages.tolerant_command_assembler). A bus
that fails (dbc.bus.ResilientBus) puts the gate into its safe state at once (brakes ramp off,
steering holds) until the bus is back; a bus given up on ends the run with a summary and rc 1.
Ground truth is written as the run goes (TruthRecorder.write_pending each tick, the file
flushed every TRUTH_FLUSH_S), so a crash loses at most the last second of it.
"""

import sys
import threading
import time
from collections import deque

from dbc import messages, secoc
from dbc.bus import send_frames
from dbc.codec import Packer, Receiver
from dbc.limits import ECU_CYCLE_S
from dbc.process import FixedLog, emit_summary, stop_on_signals
from dbc.realtime import RT_PRIORITY_PLANT, drop_realtime, lock_memory, rss_bytes, set_fifo
from plant.gate import SafetyGate

TICK_S = 0.002                       # real-time loop period: two 1 kHz steps per wake-up
STATE_PERIOD_S = 0.010               # VEH_* GenMsgCycleTime
SCENARIO_PERIOD_S = 0.100            # SCN_* GenMsgCycleTime
LOCKSTEP_COMMAND_TIMEOUT_S = 10.0    # wall time without a command before a lockstep run gives up
REPUBLISH_WAIT_S = 0.2               # while waiting for the ECU, re-announce the current sample
TRUTH_FLUSH_S = 1.0                  # ground truth reaches the file at least this often (wall s)
RSS_EVERY_S = 10.0                   # resident-memory sample period (wall s) for the summary: a long run must not grow
RSS_SAMPLES = 4096                   # ... at most this many kept (11 h)
ACCEPT_LOG = 4096                    # gate acceptances kept for the fault campaign's recovery figure


class PlantProcess:
    def __init__(self, bus, scenario, params, lockstep=False, truth_path=None, wait_for_ecu_s=30.0,
                 silence_at_s=None, silence_for_s=0.0, noise=False, seed=None, time_dilation=1.0):
        from plant.track import Track
        from plant.vehicle import VehicleSim
        self.bus = bus
        self.scenario = scenario
        self.track = Track(scenario, params) if scenario.track is not None else None
        self.info = self.track.info() if self.track else scenario.bus_info(params)
        self.sim = VehicleSim(params, self.track.scenario if self.track else scenario, seed=seed, noise=noise)
        self.lockstep = lockstep
        self.wait_for_ecu_s = wait_for_ecu_s
        self.time_dilation = time_dilation   # wall seconds per simulated second (emulated guests: > 1)
        self.silence = (silence_at_s, silence_at_s + silence_for_s) if silence_at_s is not None else None
        self.packer = Packer()
        self.receiver = Receiver(accept=messages.COMMAND_MESSAGES + messages.ECU_TELEMETRY_MESSAGES + (messages.COMMAND_AUTH,),
                                 # early commands: an intruder (dbc.integrity)
                                 rhythm=() if lockstep else messages.COMMAND_MESSAGES, lockstep=lockstep)
        # SecOC profile on: commands reach the assembler (and the gate) only from verified samples
        self.secure = secoc.process_input((messages.COMMAND_AUTH,))
        self.commands = messages.tolerant_command_assembler(ECU_CYCLE_S, wall_clock=not lockstep)
        self.gate = SafetyGate()
        self.truth = None
        if truth_path:
            from plant.truth import TruthRecorder
            self.truth = TruthRecorder(truth_path)
        self._inbox = deque()
        self._inbox_ready = threading.Condition()
        self._ecu_seen = threading.Event()
        self.stop_requested = False
        self.plant_state = "WAITING"      # PLANT_STATUS: WAITING -> RUNNING -> ENDED (dbc.messages.PLANT_STATES)
        self.frames_sent = 0
        self.samples = 0              # state samples published (their alive counter is samples % 16)
        self.announcements = 0        # scenario announcements published
        self.overruns = 0
        self.rebases = 0              # local-frame changes of a track (plant.track)
        self.max_lateness_s = 0.0
        self.send_errors = 0
        self.sched = "SCHED_OTHER (lockstep: not real time)"
        self.ecu_mode = None          # latest ecu_mode from ECU_STATUS
        self.accept_log = FixedLog(ACCEPT_LOG, 3)   # [monotonic reception time, ecu_cycle, ecu_mode of that cycle] of accepted commands
        self.applied_log = FixedLog(ACCEPT_LOG, 7)  # [monotonic reception time, ecu_cycle, angle, 4 torques] of accepted commands (hil attack)
        self.t0_monotonic = None      # monotonic time of model time 0 (real time)
        self._modes = {}              # ecu_cycle -> ecu_mode of the latest status frames
        self._last_truth_flush = time.monotonic()
        self.rss = [rss_bytes()]
        self._last_rss = time.monotonic()
        self.error = None

    # --- bus side ---------------------------------------------------------------------------
    def _rx_loop(self):
        try:
            self._receive()
        except Exception as exc:    # never silently: the run ends with the cause (plant safe state on the way)
            if not self.stop_requested:
                self.error = f"receive thread died: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                print(f"plant: {self.error}", file=sys.stderr, flush=True)

    def _receive(self):
        secoc.receive_loop(self.bus, self.secure, self._receive_frame, lambda: self.stop_requested)

    def _receive_frame(self, frame, now):
        accepted = self.receiver.feed(frame, now=now)
        if accepted is None:
            return
        name, values, counter = accepted
        if name == "ECU_STATUS":
            self._ecu_seen.set()
            self.ecu_mode = int(values["ecu_mode"])
            cycle = int(values["ecu_cycle"])
            self._modes[cycle] = self.ecu_mode
            if len(self._modes) > 16:
                self._modes.pop(next(iter(self._modes)))
            row = self.accept_log.last_row()
            if row is not None and row[1] == cycle and row[2] != row[2]:     # NaN: its mode not yet known
                row[2] = self.ecu_mode          # the status frame follows its cycle's command
        command = self.commands.feed(name, values, counter, now)
        if command is not None:
            with self._inbox_ready:
                self._inbox.append((command, now))
                self._inbox_ready.notify()

    def _send(self, frames):
        frames = list(frames)
        failed = send_frames(self.bus, frames)       # one write on the loopback bus (dbc.wsframes)
        self.frames_sent += len(frames) - failed
        self.send_errors += failed

    def _silent(self) -> bool:
        return self.silence is not None and self.silence[0] <= self.sim.time_s < self.silence[1]

    def publish_state(self):
        if self._silent():
            return
        state = self.sim.measurement(self.sim.step_count)
        self.gate.note_applied(state.brake_torque_nm)
        self._send(messages.state_frames(self.packer, state, self.sim.dt_s, self.samples % 16, freshness=self.samples))
        self.samples += 1

    def publish_scenario(self):
        if self._silent():
            return
        self._send(messages.scenario_frames(self.packer, self.info, self.announcements % 16, freshness=self.announcements))
        self._send(messages.plant_status_frames(self.packer, self.plant_state))
        self.announcements += 1

    def _set_plant_state(self, state: str):
        if state != self.plant_state:
            self.plant_state = state
            if not self._silent():
                self._send(messages.plant_status_frames(self.packer, state))    # a change goes out at once

    def announce_end(self):
        """The scenario reached its duration: ENDED on the bus, a few times (one may be lost), so the
        ECU stops cleanly instead of cycling in FAULT until it is killed."""
        self.plant_state = "ENDED"
        for _ in range(messages.PLANT_END_REPEATS):
            self._send(messages.plant_status_frames(self.packer, "ENDED"))
            time.sleep(STATE_PERIOD_S * self.time_dilation)

    # --- simulation side ------------------------------------------------------------------------
    def _offer(self, command, now_s, received_at_s, received_monotonic):
        conflict = self.receiver.conflict(received_monotonic, messages.COMMAND_MESSAGES) is not None   # dbc.integrity
        if self.gate.offer(command, now_s, received_at_s, conflict) and len(self.accept_log) < ACCEPT_LOG:
            cycle = command.ecu_cycle % 65536
            self.accept_log.append([round(received_monotonic, 6), cycle, self._modes.get(cycle)])
            self.applied_log.append([round(received_monotonic, 6), cycle, command.road_wheel_angle_cmd_rad, *command.brake_torque_cmd_nm])

    def _bus_failed(self, now_s: float) -> bool:
        """The bus is down or the receive thread died: safe state now; True once the run must end."""
        if getattr(self.bus, "down", False) or self.error:
            self.gate.release(now_s)
        if getattr(self.bus, "gave_up", False) and self.error is None:
            self.error = f"bus {self.bus.spec} given up after {self.bus.give_up_s:.1f} s ({self.bus.cause})"
        return self.error is not None

    def _flush_truth(self, force: bool = False):
        now = time.monotonic()
        if now - self._last_rss >= RSS_EVERY_S and len(self.rss) < RSS_SAMPLES:
            self.rss.append(rss_bytes())
            self._last_rss = now
        if self.truth is None:
            return
        self.truth.write_pending()
        now = time.monotonic()
        if force or now - self._last_truth_flush >= TRUTH_FLUSH_S:
            self.truth.flush()
            self._last_truth_flush = now

    def _apply_gate(self):
        self.sim.set_command(self.gate.angle_rad, self.gate.brake_nm)

    def _step(self):
        self.sim.step()
        if self.truth is not None:
            self.truth.append(self.sim)
        if self.track is not None and self.track.due(self.sim.x_m):
            self._rebase()

    def _rebase(self):
        """A track's segment has ended: the next local frame, and its manoeuvre announced before
        the first sample in it (plant.track), so a receiver never pairs a sample with the wrong frame."""
        dx, dy = self.track.advance()
        self.sim.rebase(dx, dy, self.track.scenario)
        self.info = self.track.info()
        self.rebases += 1
        self.publish_scenario()

    def run_realtime(self):
        self.sched = f"{set_fifo(RT_PRIORITY_PLANT)}, {lock_memory()}"
        # hold the car at its initial state (published, not integrated) until the ECU is up
        deadline = time.monotonic() + self.wait_for_ecu_s
        waited = 0
        wait_t0 = time.monotonic()
        period_wall = STATE_PERIOD_S * self.time_dilation
        while not self._ecu_seen.is_set() and time.monotonic() < deadline and not self.stop_requested:
            self.publish_state()
            if waited % round(SCENARIO_PERIOD_S / STATE_PERIOD_S) == 0:
                self.publish_scenario()
            waited += 1
            # an absolute schedule while waiting too: a rhythm of 10 ms + the publish time (~11 ms) put the
            # first samples' phase up to 12 ms before the run's, and a receiver's slot (the earliest phase of
            # its last 64 frames, dbc.integrity.Rhythm) that early let a counter-pre-empting forger through
            self._ecu_seen.wait(max(0.0, wait_t0 + waited * period_wall - time.monotonic()))
        print(f"plant: scenario starts ({'ECU seen' if self._ecu_seen.is_set() else 'no ECU status yet'})",
              file=sys.stderr, flush=True)
        self._set_plant_state("RUNNING")
        sim_steps_per_tick = TICK_S / self.sim.dt_s
        dil = self.time_dilation
        tick_wall = TICK_S * dil
        if waited:                             # the run starts on the waiting rhythm's next slot: the same phase
            time.sleep(max(0.0, wait_t0 + waited * period_wall - time.monotonic()))   # (dbc.integrity.Rhythm)
        t0 = time.monotonic()
        self.t0_monotonic = t0
        k = 0
        next_state_t = 0.0
        next_scenario_t = 0.0
        duration = self.scenario.duration_s
        while not self.stop_requested and self.sim.time_s < duration - 1e-9:
            tick = t0 + k * tick_wall
            delay = tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            lateness = now - tick
            self.max_lateness_s = max(self.max_lateness_s, lateness)
            if lateness > tick_wall:
                self.overruns += 1
            model_now = (now - t0) / dil          # the gate judges freshness on the model's clock
            while self._inbox:
                command, received_at = self._inbox.popleft()
                self._offer(command, model_now, (received_at - t0) / dil, received_at)
            if self._bus_failed(model_now):
                print(f"plant: stopping: {self.error}", file=sys.stderr, flush=True)
                break
            self.gate.tick(model_now, TICK_S)
            self._apply_gate()
            # integrate up to the wall clock: the world does not wait for a late plant
            due = int(round(model_now / self.sim.dt_s)) - self.sim.step_count
            for _ in range(max(0, min(due, int(50 * sim_steps_per_tick)))):
                self._step()
                if self.sim.time_s >= next_state_t - 1e-9:
                    self.publish_state()
                    next_state_t += STATE_PERIOD_S
                if self.sim.time_s >= next_scenario_t - 1e-9:
                    self.publish_scenario()
                    next_scenario_t += SCENARIO_PERIOD_S
            self._flush_truth()
            k = max(k + 1, int((time.monotonic() - t0) / tick_wall))   # late: skip ticks, never burst

    def run_lockstep(self):
        steps_per_cycle = int(round(ECU_CYCLE_S / self.sim.dt_s))
        duration = self.scenario.duration_s
        self.publish_scenario()
        self.publish_state()
        cycles = 0
        last_progress = time.monotonic()
        while not self.stop_requested and self.sim.time_s < duration - 1e-9:
            with self._inbox_ready:
                if not self._inbox:
                    self._inbox_ready.wait(REPUBLISH_WAIT_S)
                item = self._inbox.popleft() if self._inbox else None
            if self._bus_failed(self.sim.time_s):
                print(f"plant: stopping: {self.error}", file=sys.stderr, flush=True)
                break
            if item is None:
                if time.monotonic() - last_progress > LOCKSTEP_COMMAND_TIMEOUT_S:
                    raise TimeoutError(f"lockstep: no valid ECU command for {LOCKSTEP_COMMAND_TIMEOUT_S:.0f} s; "
                                       f"is `ecu run --lockstep` on the same bus?")
                # announce the sample again (same plant_step): the ECU may not have been listening yet, or may
                # have voided it (its frames spread over more than the late-frame window on a loaded machine:
                # seen once in a lockstep campaign run, which then stalled until LOCKSTEP_COMMAND_TIMEOUT_S)
                if cycles == 0:
                    self.publish_scenario()
                self.publish_state()
                continue
            last_progress = time.monotonic()
            self._set_plant_state("RUNNING")
            command, received_at = item
            self._offer(command, self.sim.time_s, self.sim.time_s, received_at)
            self._apply_gate()
            for _ in range(steps_per_cycle):
                self._step()
            self.gate.tick(self.sim.time_s, ECU_CYCLE_S)
            cycles += 1
            if cycles % round(SCENARIO_PERIOD_S / ECU_CYCLE_S) == 0:
                self.publish_scenario()
            self.publish_state()
            self._flush_truth()

    def run(self) -> dict:
        rx = threading.Thread(target=self._rx_loop, name="plant-rx", daemon=True)
        rx.start()
        wall0, cpu0 = time.monotonic(), time.process_time()
        try:
            (self.run_lockstep if self.lockstep else self.run_realtime)()
            if self.error is None and not self.stop_requested and self.sim.time_s >= self.scenario.duration_s - 1e-9:
                self.announce_end()
        except TimeoutError as exc:
            self.error = str(exc)
        finally:
            self.stop_requested = True
            drop_realtime()          # the truth file is written after the real-time part, not at FIFO priority
            rx.join(1.0)
            if self.truth is not None:
                self.truth.close()
        self.rss.append(rss_bytes())
        if self.error is None and getattr(self.bus, "down", False):
            self.error = f"scenario ended with the bus {self.bus.spec} down ({self.bus.cause})"
        wall = time.monotonic() - wall0
        return {"mode": "lockstep" if self.lockstep else "realtime", "scenario": self.scenario.name,
                "sim_time_s": round(self.sim.time_s, 6), "steps": self.sim.step_count, "dt_s": self.sim.dt_s,
                "wall_time_s": round(wall, 3), "cpu_time_s": round(time.process_time() - cpu0, 3),
                "realtime_factor": round(self.sim.time_s / wall, 2) if wall > 0 else None,
                "overruns": self.overruns, "max_lateness_ms": round(self.max_lateness_s * 1e3, 3),
                "samples_published": self.samples, "rebases": self.rebases,
                "rss_mb": [round(r / 2 ** 20, 2) for r in self.rss], "frames_sent": self.frames_sent,
                "plant_state": self.plant_state, "send_errors": self.send_errors,
                "gate": self.gate.stats(), "rx": self.receiver.stats(), "commands": self.commands.stats(),
                "sched": self.sched, "error": self.error, "t0_monotonic": self.t0_monotonic,
                "gate_accepts": self.accept_log.tolist(), "gate_applied": self.applied_log.tolist(),
                "secoc": self.secure.stats() if self.secure is not None else None, "truth_rows": self.truth.rows_written if self.truth else None,
                "bus": self.bus.status() if hasattr(self.bus, "status") else None}


def main(args) -> int:
    from dbc.bus import BusSpecError, ResilientBus
    from plant.params import load_vehicle_params
    from plant.scenario import ScenarioError, load_scenario
    try:
        scenario = load_scenario(args.scenario)
        params = load_vehicle_params(args.params) if args.params else load_vehicle_params()
        bus = ResilientBus(args.bus, who="plant", give_up_s=args.bus_give_up_s)
    except (ScenarioError, BusSpecError, FileNotFoundError) as exc:
        print(f"plant run: {exc}", file=sys.stderr)
        return 2
    try:   # the scenario must fit the DBC (positions, duration) before anything runs
        if scenario.track is not None:
            from plant.track import check_geometry
            check_geometry(scenario, params, ValueError)
        messages.scenario_frames(Packer(), scenario.bus_info(params), 0)
    except ValueError as exc:
        bus.shutdown()
        print(f"plant run: scenario {scenario.name} does not fit the bus contract ({exc}); shorten or rescale it", file=sys.stderr)
        return 2
    process = PlantProcess(bus, scenario, params, lockstep=args.lockstep, truth_path=args.truth,
                           wait_for_ecu_s=args.wait_for_ecu, silence_at_s=args.silence_at, silence_for_s=args.silence_for,
                           noise=args.noise, seed=args.seed, time_dilation=args.time_dilation)

    stop_on_signals(process)
    print(f"plant: {scenario.name} on {args.bus} ({'lockstep' if args.lockstep else 'real time'})", file=sys.stderr, flush=True)
    try:
        summary = process.run()
    finally:
        bus.shutdown()
    emit_summary(summary, args.summary)
    return 1 if summary["error"] else 0
