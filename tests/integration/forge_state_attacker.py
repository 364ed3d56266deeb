"""A state forger for the real-process test: its own OS process on the live loopback bus. From
--start-s after it first sees the plant's state for --for-s, it answers every genuine VEH_* frame
with a forged one --lag-s after it (0: at once): the same message with the counter one ahead
(pre-empting the genuine next frame) and the pose --dx-m along x (30 m back). With --predict the
forged frames are the next sample as the genuine one predicts it (plant_step + 1, the pose moved on
by the last genuine speeds over plant_dt), so a sample that mixes both senders' frames is as
plausible as an all-forged one. Prints one JSON line (what it sent)."""

import argparse
import json
import math
import sys
import time
from collections import deque

from dbc import loopback
from dbc.bus import open_bus
from dbc.busenv import parse_spec
from dbc.codec import Packer, load_contract


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bus", required=True)
    ap.add_argument("--start-s", type=float, default=1.0)
    ap.add_argument("--for-s", type=float, default=0.6)
    ap.add_argument("--timeout-s", type=float, default=90.0)
    ap.add_argument("--lag-s", type=float, default=0.0, help="send each forged frame this long after the genuine one")
    ap.add_argument("--dx-m", type=float, default=-30.0, help="the forged pose this far along x from the genuine one")
    ap.add_argument("--predict", action="store_true", help="forge the next sample as the genuine one predicts it")
    args = ap.parse_args()
    port = parse_spec(args.bus).port
    deadline = time.monotonic() + args.timeout_s
    while not loopback.is_listening(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    contract, packer = load_contract(), Packer()
    veh = {contract.spec(n).frame_id: n for n in contract.specs if n.startswith("VEH_")}
    bus = open_bus(args.bus)
    first, sent = None, 0
    last = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0, "plant_dt": 0.01}     # the genuine speeds and step seen last
    # forged frames waiting for their time (genuine reception + lag), in that order: each genuine frame gets its
    # own forged one --lag-s after it, however many frames of the 6 VEH_* messages arrive together (sleeping the
    # lag per frame sent at most one frame per lag, ~70 of the ~360 genuine frames, late and at a drifting phase)
    pending = deque()
    try:
        while time.monotonic() < deadline:
            while pending and pending[0][0] <= time.monotonic():
                bus.send(pending.popleft()[1])
                sent += 1
            wait = min(0.1, max(0.0, pending[0][0] - time.monotonic())) if pending else 0.1
            try:
                msg = bus.recv(wait)
            except Exception as exc:            # the run ended and the bus went away
                print(f"forge_state_attacker: bus closed: {type(exc).__name__}: {exc}", file=sys.stderr)
                break
            if msg is None or msg.arbitration_id not in veh:
                continue
            now = time.monotonic()
            first = first or now
            if now - first < args.start_s:
                continue
            if now - first > args.start_s + args.for_s:
                if not pending:
                    break
                continue
            values = contract.decode_raw(msg.arbitration_id, bytes(msg.data))
            last.update({k: v for k, v in values.items() if k in last})
            counter = (int(values.pop("alive_counter")) + 1) % 16
            values.pop("crc8")
            if args.predict and "plant_step" in values:
                values["plant_step"] += 1
            if args.predict and "x" in values:
                dt, yaw = last["plant_dt"], values["yaw"]
                values["x"] += (last["vx"] * math.cos(yaw) - last["vy"] * math.sin(yaw)) * dt
                values["y"] += (last["vx"] * math.sin(yaw) + last["vy"] * math.cos(yaw)) * dt
                values["yaw"] += last["yaw_rate"] * dt
            if "x" in values:
                values["x"] = max(values["x"] + args.dx_m, 0.0)
            forged = packer.pack(veh[msg.arbitration_id], values, counter=counter, saturate=True)
            if args.lag_s > 0:
                pending.append((now + args.lag_s, forged))
            else:
                bus.send(forged)
                sent += 1
    finally:
        try:
            bus.shutdown()
        except Exception:
            pass
    print(json.dumps({"sent_frames": sent}), flush=True)
    return 0 if sent else 1


if __name__ == "__main__":
    sys.exit(main())
