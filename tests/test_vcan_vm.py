"""Real SocketCAN vcan0: natively where the kernel has it, else in one virtme-ng VM boot.

Everything that needs vcan0 runs as a list of shell steps (``GUEST_STEPS``) in ONE
run (one VM boot per test session: a boot costs ~20-40 s, and each Python start
in the emulated guest several seconds more). Each step writes its own result
files into a shared results directory; the tests below only read them on the
host.

To add a step (e.g. ``hil bus-check``, an ECU+plant run): append a
``GuestStep(name, shell)`` to ``GUEST_STEPS`` and add a test that reads
``vcan_run.step(name)`` (``.rc``, ``.out``, ``.err``, ``.seconds``) and/or files
the step wrote under ``$OUT`` (``vcan_run.out_dir``). In a step: ``$OUT``
results dir, ``$PY`` python, ``$CHANNEL`` (vcan0), ``$REPO`` repo root; in the
VM ``hil`` etc. are on PATH and ``HIL_IN_VM=1`` (scale timing there: TCG
emulation is several times slower than native).

Mode: vcan0 usable natively -> native; else the VM if its tooling is there
(``tools/install_system_deps.sh``, ``pip install -e '.[test]'``); else skip,
or FAIL when CI=true (CI installs the tooling, so missing tooling is a bug).
"""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from tools.vcan import vcan_status, vcan_up
from tools.vm import vm_available
from tools.vm_steps import GuestStep, StepResult, run_steps

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
N_FRAMES = 50
RUN_TIMEOUT_S = 900  # whole run incl. boot; TCG on a busy 2-core host has taken >200 s
TIME_DILATION = 20   # in the guest one 35 ms ECU cycle takes 700 ms of wall time
# send deadline 30 ms of model time = 600 ms of wall time: a solve in the emulated guest takes
# several hundred times longer than natively; function is what is tested here, not deadlines
SEND_DEADLINE_MS = 30
SHORT_SCENARIO_S = 3.0

# Sent from one process, received in another (both on socketcan vcan0).
PEER_PY = r'''
import json, sys, time, os
mode, channel, frames_path, out_dir = sys.argv[1:5]
ready = os.path.join(out_dir, "receiver.ready")
frames = json.load(open(frames_path))
import can  # slow in the guest: both peers import in parallel
if mode == "recv":
    bus = can.Bus(interface="socketcan", channel=channel)
    open(ready, "w").write("ready\n")
    got, deadline = [], time.monotonic() + 60
    while len(got) < len(frames) and time.monotonic() < deadline:
        m = bus.recv(timeout=1.0)
        if m is not None and not m.is_error_frame:
            got.append({"id": m.arbitration_id, "ext": m.is_extended_id, "data": m.data.hex()})
    bus.shutdown()
    json.dump(got, open(os.path.join(out_dir, "received.json"), "w"))
    print(f"received {len(got)}/{len(frames)} frames")
    sys.exit(0 if got == frames else 1)
else:
    deadline = time.monotonic() + 120
    while not os.path.exists(ready):
        if time.monotonic() > deadline:
            sys.exit("receiver never became ready")
        time.sleep(0.05)
    bus = can.Bus(interface="socketcan", channel=channel)
    for f in frames:
        bus.send(can.Message(arbitration_id=f["id"], is_extended_id=f["ext"],
                             data=bytes.fromhex(f["data"])))
        time.sleep(0.002)
    bus.shutdown()
    print(f"sent {len(frames)} frames")
'''


def expected_frames(n: int = N_FRAMES) -> list[dict]:
    """Standard and (every 5th) extended ids, DLC 0..8, distinct payloads."""
    out = []
    for i in range(n):
        ext = i % 5 == 4
        dlc = i % 9
        out.append({
            "id": (0x18DA0000 + i) if ext else (0x100 + i),
            "ext": ext,
            "data": bytes((i * 7 + k) & 0xFF for k in range(dlc)).hex(),
        })
    return out


def guest_steps() -> list[GuestStep]:
    """The steps of the one vcan0 run. Append new steps here."""
    return [
        # plain shell: each Python start costs seconds in the guest
        GuestStep("env", 'uname -r; "$PY" -V; ip -d link show "$CHANNEL" && '
                         'grep -qx 280 "/sys/class/net/$CHANNEL/type" && '
                         '[ $(( $(cat "/sys/class/net/$CHANNEL/flags") & 1 )) -eq 1 ] && echo "$CHANNEL is up"'),
        GuestStep("candump_start", 'candump -L "$CHANNEL" > "$OUT/trace.log" 2> "$OUT/candump.err" & '
                                   'echo $! > "$OUT/candump.pid"; sleep 1; kill -0 "$(cat "$OUT/candump.pid")"'),
        GuestStep("sendrecv",
                  '"$PY" "$OUT/peer.py" recv "$CHANNEL" "$OUT/frames.json" "$OUT" > "$OUT/recv.log" 2>&1 & '
                  'rpid=$!; '
                  '"$PY" "$OUT/peer.py" send "$CHANNEL" "$OUT/frames.json" "$OUT"; src=$?; '
                  'wait $rpid; rrc=$?; cat "$OUT/recv.log"; echo "send=$src recv=$rrc"; '
                  '[ $src -eq 0 ] && [ $rrc -eq 0 ]'),
        GuestStep("candump_stop", 'sleep 0.5; kill -INT "$(cat "$OUT/candump.pid")"; '
                                  'wait "$(cat "$OUT/candump.pid")"; wc -l < "$OUT/trace.log"'),
        # the project on vcan0, recorded by can-utils into a trace of its own
        GuestStep("bus_check", '"$PY" -m tools.cli bus-check --bus "socketcan:$CHANNEL" --duration 2 --json '
                               '> "$OUT/bus_check.json"; rc=$?; cat "$OUT/bus_check.json"; [ $rc -eq 0 ]'),
        # the ECU + plant trace starts after bus-check: bus-check sends ECU_STEER_CMD and VEH_TIME
        # with alive counters of its own, so in one trace the ECU's first command could follow
        # bus-check's last frame with the same counter (counter_repeated) or 4+ ahead (counter_jump),
        # as any receiver would see two sessions on one id
        GuestStep("hil_candump_start", 'candump -L "$CHANNEL" > "$OUT/hil_trace.log" 2> "$OUT/hil_candump.err" & '
                                       'echo $! > "$OUT/hil_candump.pid"; sleep 1; kill -0 "$(cat "$OUT/hil_candump.pid")"'),
        # ECU and plant as two processes on vcan0, real time stretched by TIME_DILATION (TCG is slow):
        # function, not deadlines
        GuestStep("ecu_plant",
                  f'HIL_BLASFEO=wheel HIL_CACHE_DIR="$HIL_CACHE" "$PY" -m ecu.cli run --bus "socketcan:$CHANNEL" --controller planar '
                  f'--time-dilation {TIME_DILATION} --send-deadline-ms {SEND_DEADLINE_MS} --summary "$OUT/ecu.json" '
                  '> "$OUT/ecu.log" 2>&1 & epid=$!; '
                  f'"$PY" -m plant.cli run --bus "socketcan:$CHANNEL" --scenario "$OUT/short.toml" '
                  f'--time-dilation {TIME_DILATION} --wait-for-ecu 400 --summary "$OUT/plant.json" > "$OUT/plant.log" 2>&1; '
                  'prc=$?; sleep 1; kill -TERM $epid; wait $epid; erc=$?; tail -c 600 "$OUT/plant.log"; '
                  'echo "plant=$prc ecu=$erc"; [ $prc -eq 0 ] && [ $erc -eq 0 ]'),
        GuestStep("hil_candump_stop", 'sleep 0.5; kill -INT "$(cat "$OUT/hil_candump.pid")"; '
                                      'wait "$(cat "$OUT/hil_candump.pid")"; wc -l < "$OUT/hil_trace.log"'),
    ]


@dataclass
class VcanRun:
    mode: str  # "native" or "vm"
    why: str
    out_dir: Path
    steps: dict[str, StepResult]
    rc: int
    stdout: str
    stderr: str
    duration_s: float

    def step(self, name: str) -> StepResult:
        r = self.steps[name]
        assert r.rc is not None, f"step {name} never finished:\n{self.log()}"
        return r

    def log(self) -> str:
        return (f"mode={self.mode} rc={self.rc} {self.duration_s:.1f}s\n--- run stdout\n"
                f"{self.stdout[-3000:]}\n--- run stderr\n{self.stderr[-3000:]}")


def _select_mode() -> tuple[str, str]:
    ok, why = vcan_status(CHANNEL)
    if not ok and hasattr(os, "geteuid") and os.geteuid() == 0:
        up, msg = vcan_up(CHANNEL)  # root and a kernel with vcan: just bring it up
        if up:
            return "native", msg
    if ok:
        return "native", why
    vm_ok, vm_why = vm_available()
    if vm_ok:
        return "vm", f"{why} -> {vm_why}"
    msg = f"vcan0 not usable natively ({why}), and {vm_why}"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI installs the vcan VM tooling, but: {msg}", pytrace=False)
    pytest.skip(msg)


@pytest.fixture(scope="module")
def vcan_run(tmp_path_factory) -> VcanRun:
    mode, why = _select_mode()
    out = tmp_path_factory.mktemp("vcan_run")
    (out / "peer.py").write_text(PEER_PY)
    (out / "frames.json").write_text(json.dumps(expected_frames()))
    from ecu import codegen
    from plant.scenario import load_scenario
    # on the host: the guest only loads the cached library. The generic BLASFEO: TCG emulates the
    # Haswell build's AVX2/FMA kernels so slowly that a solve took 700 ms in the guest
    os.environ["HIL_BLASFEO"] = "wheel"
    try:
        codegen.build("planar", progress=True)
    finally:
        del os.environ["HIL_BLASFEO"]
    text = Path(load_scenario("nominal").path).read_text()
    (out / "short.toml").write_text(re.sub(r"(?m)^duration_s = .*$", f"duration_s = {SHORT_SCENARIO_S}", text))
    os.environ["HIL_CACHE"] = str(codegen.cache_root())
    steps = guest_steps()
    extra = {"env": {"HIL_CACHE": os.environ["HIL_CACHE"]}} if mode == "vm" else {}
    cp, results = run_steps(steps, out, in_vm=(mode == "vm"), channel=CHANNEL,
                            timeout_s=RUN_TIMEOUT_S, **extra)
    run = VcanRun(mode, why, out, results, cp.returncode, cp.stdout or "", cp.stderr or "",
                  cp.duration_s)
    print(f"\nvcan run: {run.mode}, {run.duration_s:.1f} s; "
          + ", ".join(f"{r.name}={r.rc}/{r.seconds}s" for r in results.values()), file=sys.stderr)
    assert run.rc == 0 and (out / "steps.done").exists(), f"the vcan run did not complete:\n{run.log()}"
    return run


def test_vcan_channel_is_up(vcan_run):
    r = vcan_run.step("env")
    assert r.rc == 0, r
    assert f"{CHANNEL} is up" in r.out, r


def test_send_receive_between_two_processes(vcan_run):
    r = vcan_run.step("sendrecv")
    assert r.rc == 0, r
    got = json.loads((vcan_run.out_dir / "received.json").read_text())
    assert got == expected_frames()


def test_candump_trace_has_the_frames(vcan_run):
    assert vcan_run.step("candump_start").rc == 0, vcan_run.step("candump_start")
    assert vcan_run.step("candump_stop").rc == 0, vcan_run.step("candump_stop")
    trace = vcan_run.out_dir / "trace.log"
    msgs = [m for m in can.LogReader(str(trace)) if not m.is_error_frame]
    assert all(m.channel == CHANNEL for m in msgs)
    seen = [{"id": m.arbitration_id, "ext": m.is_extended_id, "data": bytes(m.data).hex()} for m in msgs]
    assert seen == expected_frames(), f"{len(seen)} frames in {trace}"
    ts = [m.timestamp for m in msgs]
    assert ts == sorted(ts) and ts[0] > 1e9  # absolute epoch times, in order


def test_bus_check_over_socketcan_vcan0(vcan_run):
    r = vcan_run.step("bus_check")
    result = json.loads((vcan_run.out_dir / "bus_check.json").read_text())
    assert r.rc == 0, r
    assert result["bus"] == f"socketcan:{CHANNEL}"
    assert result["sent"] == 400 and result["lost"] == 0 and result["rejected"] == 0


def test_ecu_and_plant_on_vcan0_and_the_candump_trace_decodes(vcan_run):
    r = vcan_run.step("ecu_plant")
    assert r.rc == 0, r
    assert vcan_run.step("hil_candump_stop").rc == 0
    plant = json.loads((vcan_run.out_dir / "plant.json").read_text())
    ecu = json.loads((vcan_run.out_dir / "ecu.json").read_text())
    assert plant["error"] is None and plant["sim_time_s"] >= SHORT_SCENARIO_S - 0.01
    cycles = SHORT_SCENARIO_S / 0.035
    assert plant["gate"]["accepted"] >= 0.8 * cycles, plant["gate"]    # the commands reached the actuators
    assert ecu["rejected_frames"] == 0 and ecu["snapshots"] > 0
    assert any(mode == "ACTIVE" for _, mode in ecu["mode_changes"])
    from tools.analyze import analyze
    result = analyze(vcan_run.out_dir / "hil_trace.log")            # the trace candump -L wrote in the guest
    assert result["bad_frames"] == 0
    assert result["scenario"]["speed_set_mps"] == 25.0
    assert result["cycles"] >= 0.8 * cycles
    assert result["collision"] is False and result["dtc_m"] > 0.2    # it did change lane past the lead
    print(f"\nvcan0 ECU+plant: {ecu['cycles']} cycles, solves {ecu['solves']} (p50 {ecu['solve_ms_p50']} ms in the guest), "
          f"deadline misses {ecu['deadline_misses']}, DTC {result['dtc_m']:.3f} m", file=sys.stderr)
