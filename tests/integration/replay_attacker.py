"""A replay attacker for the real-process test: its own OS process on the live loopback bus.
It follows the ECU's cycle on the bus and, from cycle --from-cycle on, sends after each live
command the genuine command pair of cycle k + --shift taken from a recorded trace, --pairs times.
Prints one JSON line (what it sent) when done."""

import argparse
import json
import sys
import time

from dbc import loopback
from dbc.bus import open_bus
from dbc.busenv import parse_spec
from dbc.codec import load_contract
from tools.analysis.reading import read_trace

LATE_S = 0.010        # send only within this long of the live command, so the replay lands before the next one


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
    ap.add_argument("--from-cycle", type=int, default=5)
    ap.add_argument("--timeout-s", type=float, default=90.0)
    args = ap.parse_args()
    pairs = recorded_pairs(args.trace)
    port = parse_spec(args.bus).port
    deadline = time.monotonic() + args.timeout_s
    while not loopback.is_listening(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    bus = open_bus(args.bus)
    steer_id = load_contract().spec("ECU_STEER_CMD").frame_id
    contract = load_contract()
    live, sent, cycles = None, 0, []
    try:
        while sent < 2 * args.pairs and time.monotonic() < deadline:
            newest, seen_at = None, None
            try:
                msg = bus.recv(0.1)
                while msg is not None:          # drain what queued up: act on the live cycle, never a stale one
                    if msg.arbitration_id == steer_id:
                        k = int(contract.decode_raw(msg.arbitration_id, bytes(msg.data))["ecu_cycle"])
                        if live is None or 0 < k - live <= 5:      # not a copy, not one of our own replayed frames
                            live = newest = k
                            seen_at = msg.timestamp
                    msg = bus.recv(0.0)
            except Exception as exc:            # the run ended and the bus went away
                print(f"replay_attacker: bus closed: {type(exc).__name__}", file=sys.stderr)
                break
            if newest is None or newest < args.from_cycle or newest + args.shift not in pairs:
                continue
            time.sleep(0.004)                 # after the genuine pair, before the next one
            if seen_at and abs(time.time() - seen_at) < 10 and time.time() - seen_at > LATE_S:
                continue                          # this process was late (a loaded machine): the replay would not
                                                  # be 20 cycles ahead any more; wait for the next cycle
            for frame in pairs[newest + args.shift]:
                bus.send(frame)
                sent += 1
            cycles.append(newest + args.shift)
    finally:
        try:
            bus.shutdown()
        except Exception:
            pass
    print(json.dumps({"sent_frames": sent, "replayed_cycles": cycles}), flush=True)
    return 0 if sent == 2 * args.pairs else 1


if __name__ == "__main__":
    sys.exit(main())
