"""One run of real processes on a real bus: loopback server (or vcan0), recorder, ECU
and plant, each its own OS process, started and stopped in order, summaries collected.
Used by `hil demo`, `hil campaign`, `hil fault-campaign` and the timing tests.

With `faults=SPEC` the ECU gets a bus of its own and the fault gateway (`hil faults`) joins it
to the plant's bus; the recorder stays on the plant's side, so the trace shows what the plant saw."""

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

from dbc.busenv import BusSpecError, free_port, parse_spec, resolve, start_loopback_server, stop_server
from tools import zygote

__all__ = ["bus_for_run", "free_port", "run_session"]
PY = sys.executable
PIDS_FILE = ".pids"         # in the run directory: "pid start-time" of each process the run started (runspec._reap)


@contextmanager
def bus_for_run(spec: str, servers: list | None = None, log_path=None):
    """Yield a concrete bus spec; a loopback bus gets its own server for the run (stopped after;
    its process is appended to `servers` when given, for tests that kill it), which admits only
    clients with this run's token (HIL_BUS_TOKEN, set here for the run and inherited by the
    processes it starts); refusals go to `log_path`."""
    spec = resolve(spec)
    if not spec.startswith("loopback"):
        yield spec
        return
    from dbc import loopback
    port = parse_spec(spec).port
    any_port = ":" not in spec               # "loopback": a bus of the run's own, on whichever port is free
    if loopback.is_listening(port):          # somebody else's bus: use a private one instead
        port = free_port()
    with loopback.run_token():
        try:
            proc = start_loopback_server(port, log_path=log_path, popen=zygote.popen)
        except BusSpecError:
            if not any_port:
                raise
            port = free_port()               # taken between the check and the bind (another run starting)
            proc = start_loopback_server(port, log_path=log_path, popen=zygote.popen)
        if log_path is not None:
            note_pid(Path(log_path).parent, proc)
        if servers is not None:
            servers.append(proc)
        try:
            yield f"loopback:{port}"
        finally:
            stop_server(proc)


@contextmanager
def secure_profile(on: bool = True):
    """`--secure` of demo, campaign and timing-bench: the SecOC profile on for the processes started
    inside (HIL_SECOC_KEY_FILE); the key is the one already given there, else a fresh one in a private
    temporary directory, deleted after. Yields the key file (None when off)."""
    import shutil
    import tempfile

    from dbc import secoc
    if not on:
        yield None
        return
    if os.environ.get(secoc.KEY_ENV):
        secoc.load_key(os.environ[secoc.KEY_ENV])        # a bad key file is an error before anything starts
        yield os.environ[secoc.KEY_ENV]
        return
    keydir = tempfile.mkdtemp(prefix="hil-key-")
    try:
        os.environ[secoc.KEY_ENV] = str(secoc.keygen(Path(keydir) / "key"))
        yield os.environ[secoc.KEY_ENV]
    finally:
        os.environ.pop(secoc.KEY_ENV, None)
        shutil.rmtree(keydir, ignore_errors=True)


def note_pid(run_dir: Path, proc) -> None:
    """Append the process to the run's pid file: a forked run process's command line is its
    zygote's, so a retried run finds what its dead worker left by these (runspec._reap)."""
    import psutil
    try:
        started = psutil.Process(proc.pid).create_time()
    except psutil.Error:
        return
    with open(run_dir / PIDS_FILE, "a") as f:
        f.write(f"{proc.pid} {started}\n")


def _start(args, log_path: Path, **kw):
    """One of the run's processes (forked from the worker's zygote when it has one, tools.zygote)."""
    log = open(log_path, "w")
    proc = zygote.popen(args, stdout=log, stderr=subprocess.STDOUT, text=True, **kw)
    note_pid(log_path.parent, proc)
    return proc, log


def _wait_for_line(path: Path, needle: str, proc, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and needle in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{path.stem} exited early: {path.read_text(errors='replace')[-800:]}")
        time.sleep(0.01)           # a forked process is ready within tens of ms: a coarse poll would dominate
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
                plant_timeout_s: float = 120.0, kill_ecu_at_s: float | None = None,
                faults: str | None = None, kill_bus_at_s: float | None = None, seed: int = 0,
                from_scenario_start: bool = False, ecu_exit_wait_s: float = 0.0, on_poll=None, key_file=None,
                attacker: list | None = None) -> dict:
    """Run plant + ECU (+ recorder) to the end of the scenario. Returns paths and both summaries.
    `faults`: a fault spec (tools.faults) for the gateway between the ECU's bus and the plant's,
    with `seed`; None: one bus, no gateway.
    `kill_ecu_at_s` / `kill_bus_at_s`: test hooks, SIGKILL the ECU / the (plant-side) bus server
    this many wall seconds after the plant starts, or after its scenario starts with
    `from_scenario_start`. `ecu_exit_wait_s`: after the plant ends, give the ECU this long to end
    on its own before SIGTERM (a bus that failed). `on_poll(seconds since the plant started)`: called
    about every 10 ms while the plant runs (progress of long runs). `key_file`: the SecOC profile on for ECU and plant
    (HIL_SECOC_KEY_FILE). `attacker`: argv of a process started on the plant's bus before the
    ECU and the plant, stopped at the end (hil attack); its log is attacker.txt."""
    from ecu import codegen
    codegen.build(controller, progress=True)     # a no-op when cached; never inside the timed run
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    if key_file is not None:
        from dbc.secoc import KEY_ENV
        env[KEY_ENV] = str(key_file)
    paths = {"trace": out / "trace.log", "truth": out / "truth.csv", "ecu_summary": out / "ecu.json",
             "plant_summary": out / "plant.json", "gateway_summary": out / "gateway.json"}
    for p in paths.values():
        if p.exists():
            p.unlink()
    procs, servers, events = [], [], {}
    with bus_for_run(bus_spec, servers, out / "bus.txt") as spec, _ecu_side(spec, faults, servers) as ecu_spec:
        env.update({k: v for k, v in os.environ.items() if k == "HIL_BUS_TOKEN"})    # this run's bus token
        try:
            if faults is not None:
                gw, log = _start([PY, "-m", "tools.cli", "faults", "--ecu-bus", ecu_spec, "--plant-bus", spec,
                                  "--spec", faults, "--seed", str(seed), "--summary", str(paths["gateway_summary"])],
                                 out / "gateway.txt", env=env)
                procs.append((gw, log))
                _wait_for_line(out / "gateway.txt", "forwarding", gw, 30)
            if record:
                rec, log = _start([PY, "-m", "tools.record", "--bus", spec, "-o", str(paths["trace"])],
                                  out / "recorder.txt", env=env)
                procs.append((rec, log))
                _wait_for_line(out / "recorder.txt", "recording", rec, 30)
            if attacker:
                from dbc.secoc import KEY_ENV
                att, log = _start([*attacker, "--bus", spec], out / "attacker.txt",
                                  env={k: v for k, v in env.items() if k != KEY_ENV})     # never the key
                procs.append((att, log))
                events["attacker"] = time.monotonic()
            mode = ["--lockstep"] if lockstep else []
            ecu, log = _start([PY, "-m", "ecu.cli", "run", "--bus", ecu_spec, "--controller", controller,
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
            t_ref = None if from_scenario_start else t_plant
            plant_log = out / "plant.txt"
            while plant.poll() is None:
                now = time.monotonic()
                if now - t_plant > plant_timeout_s:
                    _stop(plant)
                    raise RuntimeError(f"plant did not finish {scenario} within {plant_timeout_s:.0f} s")
                if t_ref is None and "scenario starts" in plant_log.read_text(errors="replace"):
                    t_ref = now
                    events["scenario_start_monotonic"] = now
                if t_ref is not None:
                    if kill_ecu_at_s is not None and "ecu_kill_monotonic" not in events and now - t_ref > kill_ecu_at_s:
                        ecu.kill()
                        events["ecu_kill_monotonic"] = time.monotonic()
                    if kill_bus_at_s is not None and "bus_kill_monotonic" not in events and now - t_ref > kill_bus_at_s:
                        servers[0].kill()
                        events["bus_kill_monotonic"] = time.monotonic()
                if ecu.poll() is not None and "ecu_exit_monotonic" not in events:
                    events["ecu_exit_monotonic"] = time.monotonic()
                if on_poll is not None:
                    on_poll(now - t_plant)
                time.sleep(0.01)
            events["plant_exit_monotonic"] = time.monotonic()
            deadline = time.monotonic() + ecu_exit_wait_s
            while ecu.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            if ecu.poll() is not None and "ecu_exit_monotonic" not in events:
                events["ecu_exit_monotonic"] = time.monotonic()
            time.sleep(0.1)        # let the last frames reach the recorder
            _stop(ecu)
            if record:
                _stop(rec)
            if faults is not None:
                _stop(gw)
        finally:
            for proc, log in procs:
                _stop(proc, 5)
                log.close()
    result = {"bus": spec, "ecu_bus": ecu_spec, "faults": faults, "scenario": scenario, "controller": controller,
              "lockstep": lockstep, **{k: str(v) for k, v in paths.items()}}
    for key in ("ecu_summary", "plant_summary", "gateway_summary"):
        p = paths[key]
        result[key.replace("_summary", "")] = json.loads(p.read_text()) if p.exists() else None
    # CPU seconds of the processes forked from a zygote (not in this process's RUSAGE_CHILDREN), by role
    forked = Counter()
    for p in [proc for proc, _ in procs] + servers:
        if getattr(p, "cpu_s", None) is not None:
            forked[zygote.ROLES.get(p.args[2], "other")] += p.cpu_s
    result["forked_cpu_s"] = {role: round(cpu_s, 3) for role, cpu_s in forked.items()}
    result["plant_returncode"] = plant.returncode
    result["ecu_returncode"] = ecu.returncode
    result["events"] = events
    return result


@contextmanager
def _ecu_side(plant_spec: str, faults: str | None, servers: list):
    """The ECU's bus: the plant's without faults, else a private loopback bus for the gateway."""
    if faults is None:
        yield plant_spec
        return
    with bus_for_run(f"loopback:{free_port()}", servers) as spec:
        yield spec
