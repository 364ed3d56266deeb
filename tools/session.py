"""One run of real processes on a real bus: loopback server (or vcan0), recorder, ECU
and plant, each its own OS process, started and stopped in order, summaries collected.
Used by `hil demo`, `hil campaign` and the timing tests."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from dbc.bus import parse, resolve

PY = sys.executable


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def bus_for_run(spec: str):
    """Yield a concrete bus spec; a loopback bus gets its own server for the run (stopped after)."""
    spec = resolve(spec)
    if not spec.startswith("loopback"):
        yield spec
        return
    from dbc import loopback
    port = parse(spec)["_port"]
    if loopback.is_listening(port):          # somebody else's bus: use a private one instead
        port = free_port()
    proc = subprocess.Popen([PY, "-m", "dbc.loopback", "--port", str(port), "--idle-exit-s", "-1"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()
        if "ready" not in line:
            raise RuntimeError(f"loopback bus server failed to start: {line.strip()}")
        yield f"loopback:{port}"
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


def _start(args, log_path: Path, **kw):
    log = open(log_path, "w")
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, text=True, **kw), log


def _wait_for_line(path: Path, needle: str, proc, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and needle in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{path.stem} exited early: {path.read_text(errors='replace')[-800:]}")
        time.sleep(0.05)
    raise RuntimeError(f"{path.stem} did not report '{needle}' within {timeout_s:.0f} s")


def _stop(proc, timeout_s=10.0):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def run_session(bus_spec: str, scenario: str, controller: str, out_dir, lockstep: bool = False,
                ecu_args=(), plant_args=(), record: bool = True, truth: bool = True,
                plant_timeout_s: float = 120.0, kill_ecu_at_s: float | None = None) -> dict:
    """Run plant + ECU (+ recorder) to the end of the scenario. Returns paths and both summaries.
    `kill_ecu_at_s`: test hook, SIGKILL the ECU this many wall seconds after the plant starts."""
    from ecu import codegen
    codegen.build(controller, progress=True)     # a no-op when cached; never inside the timed run
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    paths = {"trace": out / "trace.log", "truth": out / "truth.csv", "ecu_summary": out / "ecu.json",
             "plant_summary": out / "plant.json"}
    for p in paths.values():
        if p.exists():
            p.unlink()
    procs = []
    with bus_for_run(bus_spec) as spec:
        try:
            if record:
                rec, log = _start([PY, "-m", "tools.cli", "record", "--bus", spec, "-o", str(paths["trace"])],
                                  out / "recorder.txt", env=env)
                procs.append((rec, log))
                _wait_for_line(out / "recorder.txt", "recording", rec, 30)
            mode = ["--lockstep"] if lockstep else []
            ecu, log = _start([PY, "-m", "ecu.cli", "run", "--bus", spec, "--controller", controller,
                               "--summary", str(paths["ecu_summary"]), *mode, *ecu_args], out / "ecu.txt", env=env)
            procs.append((ecu, log))
            # no need to wait for the ECU: the plant holds its initial state until ECU status frames
            # appear (real time) or advances only on commands (lockstep)
            plant_cmd = [PY, "-m", "plant.cli", "run", "--bus", spec, "--scenario", scenario,
                         "--summary", str(paths["plant_summary"]), *mode, *plant_args]
            if truth:
                plant_cmd += ["--truth", str(paths["truth"])]
            plant, log = _start(plant_cmd, out / "plant.txt", env=env)
            procs.append((plant, log))
            t_plant = time.monotonic()
            killed = False
            while plant.poll() is None:
                if time.monotonic() - t_plant > plant_timeout_s:
                    _stop(plant)
                    raise RuntimeError(f"plant did not finish {scenario} within {plant_timeout_s:.0f} s")
                if kill_ecu_at_s is not None and not killed and time.monotonic() - t_plant > kill_ecu_at_s:
                    ecu.kill()
                    killed = True
                time.sleep(0.02)
            time.sleep(0.1)        # let the last frames reach the recorder
            _stop(ecu)
            if record:
                _stop(rec)
        finally:
            for proc, log in procs:
                _stop(proc, 5)
                log.close()
    result = {"bus": spec, "scenario": scenario, "controller": controller, "lockstep": lockstep,
              **{k: str(v) for k, v in paths.items()}}
    for key in ("ecu_summary", "plant_summary"):
        p = paths[key]
        result[key.replace("_summary", "")] = json.loads(p.read_text()) if p.exists() else None
    result["plant_returncode"] = plant.returncode
    return result
