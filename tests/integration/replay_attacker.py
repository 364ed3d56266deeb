"""A replay attacker for the real-process test: its own OS process on the live loopback bus.
It follows the ECU's cycle on the bus and, from cycle --from-cycle on, sends after each live
command the genuine command pair of cycle k + --shift taken from a recorded trace, --pairs times.
Prints one JSON line (what it sent) when done."""

import argparse
import json
import sys
import time

from dbc import loopback
from dbc.bus import open_bus, parse
from dbc.codec import load_contract
from tools.analysis.reading import read_trace


def recorded_pairs(trace: str) -> dict:
    contract = load_contract()
    brake, steer = contract.spec("ECU_BRAKE_CMD"), contract.spec("ECU_STEER_CMD")
    frames, _ = read_trace(trace)
    last_brake, pairs = None, {}
    for f in frames:
        if f.arbitration_id == brake.frame_id:
            last_brake = f
        elif f.arbitration_id == steer.frame_id and last_brake is not None:
            cycle = int(contract.decode_raw(f.arbitration_id, bytes(f.data))["ecu_cycle"])
            pairs.setdefault(cycle, (last_brake, f))
    return pairs


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bus", required=True)
    ap.add_argument("--trace", required=True)
    ap.add_argument("--shift", type=int, default=20)
    ap.add_argument("--pairs", type=int, default=77)
    ap.add_argument("--from-cycle", type=int, default=15)
    ap.add_argument("--timeout-s", type=float, default=30.0)
    args = ap.parse_args()
    pairs = recorded_pairs(args.trace)
    port = parse(args.bus)["_port"]
    deadline = time.monotonic() + args.timeout_s
    while not loopback.is_listening(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    bus = open_bus(args.bus)
    steer_id = load_contract().spec("ECU_STEER_CMD").frame_id
    contract = load_contract()
    live, sent, cycles = None, 0, []
    try:
        while sent < 2 * args.pairs and time.monotonic() < deadline:
            msg = bus.recv(0.1)
            if msg is None or msg.arbitration_id != steer_id:
                continue
            k = int(contract.decode_raw(msg.arbitration_id, bytes(msg.data))["ecu_cycle"])
            if live is not None and not 0 < k - live <= 5:
                continue                      # a copy, or one of our own replayed frames
            live = k
            if k < args.from_cycle or k + args.shift not in pairs:
                continue
            time.sleep(0.004)                 # after the genuine pair, before the next one
            for frame in pairs[k + args.shift]:
                bus.send(frame)
                sent += 1
            cycles.append(k + args.shift)
    finally:
        bus.shutdown()
    print(json.dumps({"sent_frames": sent, "replayed_cycles": cycles}), flush=True)
    return 0 if sent == 2 * args.pairs else 1


if __name__ == "__main__":
    sys.exit(main())
