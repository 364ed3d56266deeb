"""hil monitor: the live view of a running ECU and plant, read back from rich's console recording."""

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rich.console import Console

from dbc.codec import Packer
from plant.scenario import load_scenario
from tools.monitor import BusView, monitor, render
from tools.session import bus_for_run, free_port


def _text(renderable, width=170) -> str:
    console = Console(record=True, width=width, file=open("/dev/null", "w"))
    console.print(renderable)
    return console.export_text()


def test_view_shows_the_ecu_status_tracking_error_and_counts_rejections():
    clock = [0.0]
    view, packer = BusView(clock=lambda: clock[0]), Packer()
    for k in range(10):
        clock[0] = k * 0.035
        view.on_message(packer.pack("ECU_STATUS", {"ecu_mode": 1, "solver_status": 0, "sqp_iterations": 1,
                                                   "qp_iterations": 4, "solve_time": 0.0012, "ecu_cycle": k,
                                                   "consecutive_misses": 0}))
    view.on_message(packer.pack("VEH_POSE", {"x": 40.0, "y": 1.25, "yaw": 0.05}))
    view.on_message(packer.pack("ECU_REF", {"y_ref": 1.0, "psi_ref": 0.0, "r_ref": 0.0}))
    bad = packer.pack("ECU_STATUS", {"ecu_mode": 3, "solver_status": 0, "sqp_iterations": 1, "qp_iterations": 4,
                                     "solve_time": 0.001, "ecu_cycle": 10, "consecutive_misses": 0})
    bad.data[0] ^= 0x01                                # the CRC no longer matches: rejected, not shown
    view.on_message(bad)
    snap = view.snapshot()
    assert snap["modes_seen"] == ["ACTIVE"] and snap["rejected"]["crc"] == 1
    # 11 ECU_STATUS frames on the wire within the last second (the rejected one too: rates are of the wire)
    assert snap["rates_hz"]["ECU_STATUS"] == pytest.approx(11.0)
    text = _text(render(snap))
    assert "ACTIVE" in text and "FAULT" not in text
    assert "+0.250 m" in text                          # y - y_ref = 1.25 - 1.0
    assert "1.20 ms" in text and "crc 1" in text


@pytest.mark.slow
def test_monitor_against_ecu_and_plant_processes_on_a_real_bus(tmp_path):
    from ecu import codegen
    codegen.build("planar", progress=True)              # a no-op when cached; never inside the run
    text = Path(load_scenario("nominal").path).read_text()
    scenario = tmp_path / "short.toml"
    scenario.write_text("\n".join("duration_s = 2.0" if line.startswith("duration_s") else line
                                  for line in text.splitlines()) + "\n")
    console = Console(record=True, width=170, file=open(tmp_path / "screen.txt", "w"))
    with bus_for_run(f"loopback:{free_port()}") as spec:
        result = {}
        watcher = threading.Thread(target=lambda: result.update(snap=monitor(spec, duration_s=12.0, console=console)))
        watcher.start()
        time.sleep(2.0)                                 # the monitor is on the bus before the run starts
        ecu = subprocess.Popen([sys.executable, "-m", "ecu.cli", "run", "--bus", spec, "--lockstep"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        plant = subprocess.run([sys.executable, "-m", "plant.cli", "run", "--bus", spec, "--lockstep",
                                "--scenario", str(scenario)], capture_output=True, text=True, timeout=120)
        ecu.terminate()
        ecu.wait(20)
        watcher.join(30)
    assert plant.returncode == 0, plant.stderr[-2000:]
    snap = result["snap"]
    assert "ACTIVE" in snap["modes_seen"]
    assert snap["rejected_total"] == 0 and snap["frames"] > 500
    screen = console.export_text()
    for needle in ("ECU", "mode", "ACTIVE", "tracking error y - y_ref", "deadline misses", "bus:"):
        assert needle in screen, needle
    assert snap["latest"]["VEH_POSE"]["x"] > 40.0      # the car drove (about 25 m/s for 2 s, from x = 0)
