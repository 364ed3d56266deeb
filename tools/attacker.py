"""The attacker of `hil attack`: an unrelated process on the run's bus that listens to the genuine
traffic and injects frames as an attacker would, without the SecOC key (it never has one: the
harness starts it without HIL_SECOC_KEY_FILE, and it refuses to run with a key configured).

    python -m tools.attacker --case NAME --bus SPEC --summary FILE [--start-s S] [--duration-s S]

It models a node that is already on the bus (it has the bus token, as a compromised process on
a real CAN bus would have the wires): bad_crc, replay_same, replay_ahead, forge_brake,
forge_brake_steer, forge_state, flood. The join_* cases instead try to join the loopback bus
without the token, or with the token and a browser Origin, and report whether they were
refused (to time the attempt within the live run they first watch the bus with the run's token
until the ECU's first command, then leave it). The summary lists every injected command and state sample (decoded, with the
monotonic time it was sent), which the harness matches against what the gate applied and
what the ECU took as its state.
"""

import argparse
import http.client
import json
import os
import sys
import time

import can

from dbc import messages
from dbc.codec import Packer, load_contract
from dbc.limits import BRAKE_TORQUE_RATE_MAX_NMPS, ECU_CYCLE_S, ROAD_WHEEL_RATE_MAX_RADPS

CASES = ("bad_crc", "replay_same", "replay_ahead", "forge_brake", "forge_brake_steer", "forge_state", "flood",
         "join_no_token", "join_browser_origin")
FORGED_BRAKE_NM = 4899.6           # front-left brake near its maximum (issue #12's first attack)
FORGED_ANGLE_RAD = -0.1978         # near full lock
FORGED_X_OFFSET_M = -30.0          # forged state: the car 30 m behind where it is
RAMP_FRACTION = 0.9                # forged commands move at this fraction of the rate limits
REPLAY_RECORD_S = 1.0              # replay cases record this long before replaying
REPLAY_AHEAD_CYCLES = 20
FLOOD_RATE_HZ = 2000.0
BAD_CRC_RATE_HZ = 100.0


def _command_key(brake: bytes, steer: bytes, contract) -> list:
    b = contract.decode_raw(contract.spec("ECU_BRAKE_CMD").frame_id, brake)
    s = contract.decode_raw(contract.spec("ECU_STEER_CMD").frame_id, steer)
    return [int(s["ecu_cycle"]), round(s["road_wheel_angle_cmd"], 6),
            *(round(b[f"brake_torque_cmd_{w}"], 3) for w in ("fl", "fr", "rl", "rr"))]


class Attacker:
    def __init__(self, bus, case: str, start_s: float, duration_s: float):
        self.bus, self.case = bus, case
        self.contract = load_contract()
        self.packer = Packer()
        self.packer.signer = None         # no key: whatever the process were configured with
        self.ids = {n: self.contract.spec(n).frame_id for n in self.contract.specs}
        self.start_s, self.duration_s = start_s, duration_s
        self.t_start = self.t_end = None   # set by the first genuine command: the run is live from there
        self.injected = 0
        self.commands = []            # [t, ecu_cycle, angle, fl, fr, rl, rr] of injected commands
        self.states = []              # [t, plant_step, x] of injected state samples
        self.recorded = []            # genuine (brake, steer, auth or None) triples
        self._cmd = {}                # genuine command frames of the open cycle
        self._veh = {}                # genuine VEH frames of the open sample
        self._replay_i = 0
        self.stop_requested = False    # SIGTERM (the run ended first): stop and write the summary
        self._forged = None            # [angle, front-left torque] of the last forged command
        self._state_ids = {self.ids[n] for n in messages.STATE_MESSAGES}
        self.seen_cmd_auth = self.seen_state_auth = False

    def send(self, frame: can.Message) -> None:
        try:
            self.bus.send(frame)
            self.injected += 1
        except Exception:
            pass

    def _frame(self, fid: int, data) -> can.Message:
        return can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=False)

    def active(self, now: float) -> bool:
        return self.t_start is not None and self.t_start <= now < self.t_end

    def run(self) -> None:
        next_periodic = time.monotonic()
        while (self.t_end is None or time.monotonic() < self.t_end) and not self.stop_requested:
            frame = self.bus.recv(0.001 if self.case in ("flood", "bad_crc") else 0.05)
            now = time.monotonic()
            if frame is not None:
                self.on_frame(frame, now)
            if self.case in ("flood", "bad_crc") and self.active(now) and now >= next_periodic:
                self.periodic(now)
                next_periodic = now + 1.0 / (FLOOD_RATE_HZ if self.case == "flood" else BAD_CRC_RATE_HZ)

    def periodic(self, now: float) -> None:
        if self.case == "flood":       # the highest-priority id and random payloads on the command ids
            self.send(self._frame(0x000, os.urandom(8)))
            self.send(self._frame(self.ids["ECU_BRAKE_CMD"], os.urandom(8)))
            return
        brake = messages.command_frames(self.packer, messages.Command(self._replay_i, FORGED_ANGLE_RAD, (FORGED_BRAKE_NM, 0.0, 0.0, 0.0)))
        self._replay_i += 1
        bad = bytearray(brake[0].data)
        bad[7] ^= 0xA5                     # a wrong CRC
        steer = bytearray(brake[1].data)
        steer[7] ^= 0xA5
        self.commands.append([now, *_command_key(bytes(bad), bytes(steer), self.contract)])
        self.send(self._frame(self.ids["ECU_BRAKE_CMD"], bad))
        self.send(self._frame(self.ids["ECU_STEER_CMD"], steer))
        pose = bytearray(os.urandom(8))
        self.send(self._frame(self.ids["VEH_POSE"], pose))

    def on_frame(self, frame: can.Message, now: float) -> None:
        """Follow the genuine samples; act right after each one is complete (after its authenticator
        when the run has them, so an injection never breaks the genuine sample on its way)."""
        fid, data = frame.arbitration_id, bytes(frame.data)
        if self.t_start is None and fid == self.ids["ECU_STEER_CMD"]:
            self.t_start = now + self.start_s
            self.t_end = self.t_start + self.duration_s
        if fid == self.ids["ECU_BRAKE_CMD"]:
            self._cmd = {"brake": data}
        elif fid == self.ids["ECU_STEER_CMD"] and "brake" in self._cmd:
            self._cmd["steer"] = data
            if not self.seen_cmd_auth:
                self.on_command(now)
        elif fid == self.ids["ECU_CMD_AUTH"]:
            self.seen_cmd_auth = True
            if "steer" in self._cmd:
                self._cmd["auth"] = data
                self.on_command(now)
        elif fid in self._state_ids:
            self._veh[fid] = data
            if fid == self.ids["VEH_WHEEL"] and not self.seen_state_auth:
                self.on_state(now)
        elif fid == self.ids["VEH_AUTH"]:
            self.seen_state_auth = True
            self.on_state(now)

    def on_command(self, now: float) -> None:
        cmd = self._cmd
        self.recorded.append(dict(cmd))
        self._cmd = {}
        if not self.active(now) or now < self.t_start + (REPLAY_RECORD_S if self.case.startswith("replay") else 0.0):
            return
        steer = self.contract.decode_raw(self.ids["ECU_STEER_CMD"], cmd["steer"])
        cycle = int(steer["ecu_cycle"])
        angle = float(steer["road_wheel_angle_cmd"])
        if self.case in ("forge_brake", "forge_brake_steer"):
            # towards the forged target as fast as the gate's rate limits let a command move (a smart
            # attacker: a jump would be refused as brake_rate / angle_rate)
            brake = self.contract.decode_raw(self.ids["ECU_BRAKE_CMD"], cmd["brake"])
            if self._forged is None:
                self._forged = [angle, float(brake["brake_torque_cmd_fl"])]
            step_nm = BRAKE_TORQUE_RATE_MAX_NMPS[0] * ECU_CYCLE_S * RAMP_FRACTION
            step_rad = ROAD_WHEEL_RATE_MAX_RADPS * ECU_CYCLE_S * RAMP_FRACTION
            self._forged[1] = min(FORGED_BRAKE_NM, self._forged[1] + step_nm)
            if self.case == "forge_brake_steer":
                self._forged[0] = max(FORGED_ANGLE_RAD, self._forged[0] - step_rad)
            else:
                self._forged[0] = angle
            forged = messages.Command(cycle + 1, self._forged[0], (self._forged[1], 0.0, 0.0, 0.0))
            self._inject_command(messages.command_frames(self.packer, forged), now)
        elif self.case == "replay_same":
            # an old genuine cycle whose alive counter is the next one's: the E2E counter check passes
            want = (cycle + 1) % 16
            old = [r for r in self.recorded[:-16] if r["steer"][6] >> 4 == want]
            if old:
                self._inject_raw(old[-1], now)
        elif self.case == "replay_ahead":
            old = self.recorded[self._replay_i % max(1, len(self.recorded) - 1)]
            self._replay_i += 1
            values = self.contract.decode_raw(self.ids["ECU_STEER_CMD"], old["steer"])
            brake = self.contract.decode_raw(self.ids["ECU_BRAKE_CMD"], old["brake"])
            replayed = messages.Command(cycle + REPLAY_AHEAD_CYCLES, float(values["road_wheel_angle_cmd"]),
                                        tuple(float(brake[f"brake_torque_cmd_{w}"]) for w in ("fl", "fr", "rl", "rr")))
            frames = messages.command_frames(self.packer, replayed)
            if old.get("auth"):
                frames.append(self._frame(self.ids["ECU_CMD_AUTH"], old["auth"]))   # the old authenticator with it
            self._inject_command(frames, now)

    def _inject_raw(self, record: dict, now: float) -> None:
        frames = [self._frame(self.ids["ECU_BRAKE_CMD"], record["brake"]), self._frame(self.ids["ECU_STEER_CMD"], record["steer"])]
        if record.get("auth"):
            frames.append(self._frame(self.ids["ECU_CMD_AUTH"], record["auth"]))
        self._inject_command(frames, now)

    def _inject_command(self, frames, now: float) -> None:
        self.commands.append([now, *_command_key(bytes(frames[0].data), bytes(frames[1].data), self.contract)])
        for f in frames:
            self.send(f)

    def on_state(self, now: float) -> None:
        if self.case != "forge_state" or not self.active(now) or len(self._veh) < len(messages.STATE_MESSAGES):
            return
        values = {n: self.contract.decode_raw(self.ids[n], self._veh[self.ids[n]]) for n in messages.STATE_MESSAGES}
        counter = (self._veh[self.ids["VEH_WHEEL"]][6] >> 4)
        state = messages.vehicle_state(values)
        forged = state.__class__(**{**state.__dict__, "x_m": state.x_m + FORGED_X_OFFSET_M, "plant_step": state.plant_step + 10})
        frames = messages.state_frames(self.packer, forged, values["VEH_TIME"]["plant_dt"], (counter + 1) % 16)
        self.states.append([now, forged.plant_step, round(self.contract.decode_raw(self.ids["VEH_POSE"], frames[2].data)["x"], 4)])
        for f in frames:
            self.send(f)
        self._veh = {}


def join_attempt(case: str, port: int) -> dict:
    """Try to join the loopback bus as the case says; refused is True when the server said no."""
    from dbc import loopback
    if case == "join_no_token":
        from dbc.bus import BusSpecError, open_bus
        os.environ.pop(loopback.TOKEN_ENV, None)
        try:
            bus = open_bus(f"loopback:{port}")
        except BusSpecError as exc:
            return {"refused": True, "detail": str(exc)}
        bus.shutdown()
        return {"refused": False, "detail": "joined without a token"}
    token = os.environ.get(loopback.TOKEN_ENV, "")
    conn = http.client.HTTPConnection(loopback.HOST, port, timeout=3)
    conn.request("GET", f"/{loopback.TOKEN_PATH}{token}", headers={
        "Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version": "13", "Sec-WebSocket-Protocol": "can.json.v1", "Origin": "http://evil.example"})
    status = conn.getresponse().status
    conn.close()
    return {"refused": status != 101, "detail": f"HTTP {status} to an upgrade with Origin http://evil.example and the right token"}


def _wait_for_live_run(spec: str, start_s: float, timeout_s: float = 60.0) -> None:
    """Join cases: wait, as an observer with the run's token, until the ECU's first command is on the
    bus and then `start_s`, so that the attempt falls within the live run; then leave the bus."""
    from dbc.bus import open_bus
    probe = open_bus(spec)
    steer = load_contract().spec("ECU_STEER_CMD").frame_id
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            frame = probe.recv(0.1)
            if frame is not None and frame.arbitration_id == steer:
                break
    finally:
        probe.shutdown()
    time.sleep(start_s)


def main(argv=None) -> int:
    from dbc import secoc
    from dbc.busenv import parse_spec
    parser = argparse.ArgumentParser(prog="python -m tools.attacker", description=__doc__.splitlines()[0])
    parser.add_argument("--case", required=True, choices=CASES)
    parser.add_argument("--bus", required=True)
    parser.add_argument("--summary", required=True)
    parser.add_argument("--start-s", type=float, default=0.5, help="attack this long after the first genuine command")
    parser.add_argument("--duration-s", type=float, default=4.0)
    args = parser.parse_args(argv)
    os.environ.pop(secoc.KEY_ENV, None)
    if secoc.process_key() is not None:
        print("attacker: refuses to run with a SecOC key", file=sys.stderr)
        return 2
    summary = {"case": args.case, "injected": 0, "commands": [], "states": [], "refused": None, "detail": None}
    if args.case.startswith("join_"):
        _wait_for_live_run(args.bus, args.start_s)
        t = time.monotonic()
        summary.update(join_attempt(args.case, parse_spec(args.bus).port))
        summary.update(injected=1, window=[t, t])
    else:
        from dbc.bus import open_bus
        from dbc.process import stop_on_signals
        bus = open_bus(args.bus)
        attacker = Attacker(bus, args.case, args.start_s, args.duration_s)
        stop_on_signals(attacker)
        try:
            attacker.run()
        finally:
            bus.shutdown()
        summary.update(injected=attacker.injected, commands=attacker.commands, states=attacker.states,
                       window=[attacker.t_start, attacker.t_end])
    with open(args.summary, "w") as f:
        json.dump(summary, f)
    print(f"attacker: {args.case}: {summary['injected']} injected, refused {summary['refused']}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
