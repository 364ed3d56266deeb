"""`hil bus-check`: two separate processes exchange E2E-protected frames over a bus.

This process sends ECU_STEER_CMD frames (ecu_cycle = sequence number) every 5 ms; a
peer process (`python -m tools.bus_check --peer`) validates each with the shared
receiver and answers with a VEH_TIME frame carrying the same number. Round-trip time,
losses and rejections on both sides are reported.
"""

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from dbc.bus import BusSpecError, open_bus, resolve
from dbc.codec import Packer, Receiver

PERIOD_S = 0.005
READY = "bus-check peer ready"


def peer(bus_spec: str, duration_s: float) -> int:
    bus = open_bus(bus_spec)
    packer, receiver = Packer(), Receiver(accept=("ECU_STEER_CMD",))
    print(READY, flush=True)
    end = time.monotonic() + duration_s
    echoed = 0
    try:
        while time.monotonic() < end:
            frame = bus.recv(0.1)
            if frame is None:
                continue
            accepted = receiver.feed(frame)
            if accepted is None:
                continue
            _, values, _ = accepted
            if int(values["ecu_cycle"]) == 65535:   # end marker
                break
            bus.send(packer.pack("VEH_TIME", {"plant_step": int(values["ecu_cycle"]), "plant_dt": 0.001, "frame_seq": 0}))
            echoed += 1
    finally:
        bus.shutdown()
    print(json.dumps({"echoed": echoed, "rejected": receiver.rejected_total}), flush=True)
    return 0


def check(bus_spec: str, duration_s: float = 3.0) -> dict:
    spec = resolve(bus_spec)
    bus = open_bus(spec)   # opens (and for loopback starts) the bus before the peer connects
    proc = subprocess.Popen([sys.executable, "-m", "tools.bus_check", "--peer", "--bus", spec, "--duration", str(duration_s + 10)],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if READY not in line:
            raise BusSpecError(f"bus-check peer did not start on {spec}: {line.strip() or 'no output'}")
        packer, receiver = Packer(), Receiver(accept=("VEH_TIME",))
        sent_at, rtt_ms = {}, []
        n_frames = int(duration_s / PERIOD_S)
        next_send = time.monotonic()
        seq = 0
        deadline = time.monotonic() + duration_s + 1.0
        while time.monotonic() < deadline and (seq < n_frames or len(rtt_ms) < len(sent_at)):
            now = time.monotonic()
            if seq < n_frames and now >= next_send:
                sent_at[seq] = time.perf_counter()
                bus.send(packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": 0.0, "ecu_cycle": seq}))
                seq += 1
                next_send += PERIOD_S
            frame = bus.recv(max(0.0, min(next_send - time.monotonic(), 0.05)) if seq < n_frames else 0.05)
            if frame is None:
                continue
            accepted = receiver.feed(frame)
            if accepted and int(accepted[1]["plant_step"]) in sent_at:
                rtt_ms.append((time.perf_counter() - sent_at[int(accepted[1]["plant_step"])]) * 1e3)
        bus.send(packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": 0.0, "ecu_cycle": 65535}))
        out, _ = proc.communicate(timeout=15)
        peer_result = json.loads(out.strip().splitlines()[-1])
    finally:
        if proc.poll() is None:
            proc.kill()
        bus.shutdown()
    rtt = np.array(rtt_ms) if rtt_ms else np.array([np.nan])
    return {"bus": spec, "sent": seq, "received": len(rtt_ms), "lost": seq - len(rtt_ms),
            "rejected": receiver.rejected_total + peer_result["rejected"],
            "rtt_ms_p50": round(float(np.percentile(rtt, 50)), 3), "rtt_ms_p99": round(float(np.percentile(rtt, 99)), 3),
            "rtt_ms_max": round(float(np.max(rtt)), 3), "duration_s": duration_s}


def main(args) -> int:
    try:
        result = check(args.bus, args.duration)
    except BusSpecError as exc:
        print(f"hil bus-check: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['bus']}: sent {result['sent']}, lost {result['lost']}, rejected {result['rejected']}, "
              f"rtt p50 {result['rtt_ms_p50']} ms, p99 {result['rtt_ms_p99']} ms, max {result['rtt_ms_max']} ms")
    return 0 if result["lost"] == 0 and result["rejected"] == 0 else 1


if __name__ == "__main__":   # the peer process that check() starts; users run `hil bus-check`
    ap = argparse.ArgumentParser(prog="python -m tools.bus_check")
    ap.add_argument("--peer", action="store_true", required=True)
    ap.add_argument("--bus", required=True)
    ap.add_argument("--duration", type=float, default=3.0)
    a = ap.parse_args()
    raise SystemExit(peer(a.bus, a.duration))
