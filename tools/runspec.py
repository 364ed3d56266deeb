"""One run as data: a self-contained specification (the full scenario, any plant-parameter
overrides, controller, calibration, seed, faults), its hash, and the task that runs it.

The spec carries the scenario's keys and the parameter overrides themselves, not paths, so a
worker on another host writes the run's scenario and parameter TOML files itself and the
hash changes whenever anything that shapes the run changes: that hash keys the results table
and makes campaigns resumable.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import resource
import time
import tomllib
import traceback
from pathlib import Path

SPEC_VERSION = 2           # bump when the meaning of a spec field changes (2: the solver's identity)
DEFAULT_CALIBRATION = "default"


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))     # a JSON string is a valid TOML basic string


def dump_toml(flat: dict) -> str:
    """Key = value TOML (the scenario and parameter loaders accept top-level keys); a dict value is a
    table after them (a track's [track])."""
    text = "".join(f"{k} = {_toml_value(v)}\n" for k, v in flat.items() if not isinstance(v, dict))
    for name, table in ((k, v) for k, v in flat.items() if isinstance(v, dict)):
        text += f"\n[{name}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in table.items())
    return text


def scenario_keys(name_or_path) -> dict:
    """The raw keys of a scenario file (checked by the plant's loader first)."""
    from plant.scenario import load_scenario
    sc = load_scenario(name_or_path)
    with open(sc.path, "rb") as fh:
        return {"name": sc.name, **tomllib.load(fh)}


def base_params() -> dict:
    """The default vehicle file's keys, flattened as plant.params does."""
    from plant.params import DEFAULT_PARAMS_PATH
    with open(DEFAULT_PARAMS_PATH, "rb") as fh:
        raw = tomllib.load(fh)
    flat = {}
    for table, content in raw.items():
        flat.update(content if isinstance(content, dict) else {table: content})
    return flat


def make_spec(scenario, controller: str, scenario_overrides: dict | None = None, params_overrides: dict | None = None,
              calibration: str = DEFAULT_CALIBRATION, seed: int | None = None, faults=None, lockstep: bool = True,
              name: str | None = None) -> dict:
    """A run's full specification. `scenario`: a shipped name, a .toml path or a dict of keys."""
    keys = dict(scenario) if isinstance(scenario, dict) else scenario_keys(scenario)
    keys.update(scenario_overrides or {})
    if name:
        keys["name"] = name
    params = None
    if params_overrides:
        params = base_params()
        unknown = sorted(set(params_overrides) - set(params))
        if unknown:
            raise ValueError(f"unknown plant parameter(s) {', '.join(unknown)}; use keys of plant/params/sedan.toml")
        params.update(params_overrides)
    return {"v": SPEC_VERSION, "scenario": keys, "params": params,
            "params_overrides": dict(params_overrides or {}), "controller": controller,
            "calibration": calibration, "solver": solver_identity(controller, calibration),
            "seed": seed, "faults": faults, "lockstep": bool(lockstep)}


def solver_identity(controller: str, calibration: str) -> str:
    """The build-cache key of the controller's solver under the run's calibration (ecu.codegen.cache_key:
    the OCP sources, the calibration, weights and build settings). In the spec, so that a campaign
    resumed after a change of weights or of the OCP runs again rather than reusing its old rows."""
    from ecu.codegen import cache_key
    with _calibration_env(calibration):
        return cache_key(controller)


@contextlib.contextmanager
def _calibration_env(name: str):
    """HIL_ECU_CALIBRATION = name for the duration of one run (the default: unset)."""
    from ecu.calibration import CALIBRATION_ENV
    before = os.environ.get(CALIBRATION_ENV)
    if name == DEFAULT_CALIBRATION:
        os.environ.pop(CALIBRATION_ENV, None)
    else:
        os.environ[CALIBRATION_ENV] = name
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(CALIBRATION_ENV, None)
        else:
            os.environ[CALIBRATION_ENV] = before


def spec_hash(spec: dict) -> str:
    """Hash of the full specification (16 hex digits): the run's key in the results table."""
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_name(spec: dict) -> str:
    return f"{spec['scenario']['name']}__{spec['controller']}"


def materialise(spec: dict, run_dir: Path) -> tuple[Path, Path | None]:
    """Write the run's scenario (and parameter) TOML into run_dir; returns their paths."""
    run_dir.mkdir(parents=True, exist_ok=True)
    keys = {k: v for k, v in spec["scenario"].items() if k != "name"}
    scenario_path = run_dir / f"{spec['scenario']['name']}.toml"
    scenario_path.write_text(dump_toml(keys))
    params_path = None
    if spec.get("params"):
        params_path = run_dir / "params.toml"
        params_path.write_text(dump_toml(spec["params"]))
    return scenario_path, params_path


def refusal(run_dir: Path) -> str | None:
    """The one-line message a process left when it refused the run (plant first, then ECU)."""
    for log in ("plant.txt", "ecu.txt"):
        path = run_dir / log
        if not path.exists():
            continue
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
        said = [ln for ln in lines if ln.startswith(("plant run:", "ecu run:", "ecu:"))]
        if said:
            return said[-1]
        if lines and ("Error" in lines[-1] or "error" in lines[-1]):
            return f"{log[:-4]}: {lines[-1]}"      # a traceback's last line names the exception
    return None


def _attempt(run_dir: Path) -> int:
    """Count this start of the run; a second start means the worker running it died."""
    marker = run_dir / ".attempts"
    n = int(marker.read_text() or 0) + 1 if marker.exists() else 1
    marker.write_text(str(n))
    return n


def _reap(run_dir: Path) -> None:
    """A retried run: stop what a dead worker's attempt left running in this run directory: the
    processes in its pid file (tools.session.note_pid; a forked one's command line is its zygote's)
    and any whose command line names the directory."""
    import psutil

    from tools.session import PIDS_FILE
    me = os.getpid()
    victims = []
    pids = run_dir / PIDS_FILE
    for line in (pids.read_text().splitlines() if pids.exists() else ()):
        try:
            pid, started = int(line.split()[0]), float(line.split()[1])
            proc = psutil.Process(pid)
            if abs(proc.create_time() - started) < 0.01:          # the same process, not a reused pid
                victims.append(proc)
        except (ValueError, IndexError, psutil.Error):
            pass
    for proc in psutil.process_iter(["pid", "cmdline"]):
        if proc.info["pid"] != me and any(str(run_dir) in part for part in (proc.info["cmdline"] or ())):
            victims.append(proc)
    for proc in victims:
        try:
            proc.kill()
        except psutil.Error:
            pass
    pids.unlink(missing_ok=True)


def _cpu_s() -> float:
    """CPU seconds of this thread and its process's finished children (the run's processes once
    waited for, unless forked from the zygote: those report their own, run_session's forked_cpu_s)."""
    own, kids = resource.getrusage(resource.RUSAGE_THREAD), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run_spec(spec: dict, run_dir: str, plant_timeout_s: float = 300.0) -> dict:
    """The Dask task: one run (loopback bus, recorder, ECU, plant) on this host; returns its row."""
    from tools.analyze import analyze
    from tools.session import PIDS_FILE, free_port, run_session
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    attempts = _attempt(run_dir)
    if attempts > 1:
        _reap(run_dir)
    else:
        (run_dir / PIDS_FILE).unlink(missing_ok=True)      # a resumed campaign's earlier start of this run
    t0, cpu0, forked_cpu_s = time.monotonic(), _cpu_s(), 0.0
    name = spec["scenario"]["name"]
    try:
        scenario_path, params_path = materialise(spec, run_dir)
        # a run of any length: the plant is given its scenario's duration twice over (lockstep under load), plus start-up
        plant_timeout_s = max(plant_timeout_s, 2.0 * float(spec["scenario"].get("duration_s", 0.0)) + 120.0)
        plant_args = ["--params", str(params_path)] if params_path else []
        extra = {"faults": spec["faults"]} if spec.get("faults") is not None else {}
        # the ECU's calibration is chosen by HIL_ECU_CALIBRATION (ecu.calibration), which run_session's
        # build and the ECU process both read; a worker runs one task at a time, so setting it is safe
        with _calibration_env(spec.get("calibration", DEFAULT_CALIBRATION)):
            run = run_session(f"loopback:{free_port()}", str(scenario_path), spec["controller"], run_dir,
                              lockstep=spec.get("lockstep", True), plant_args=plant_args,
                              plant_timeout_s=plant_timeout_s, **extra)
        forked_cpu_s = sum(run.get("forked_cpu_s", {}).values())
        if run["plant"] is None or run["plant"].get("error") or run["ecu"] is None:
            why = (run["plant"] or {}).get("error") or refusal(run_dir)
            raise RuntimeError(why or f"run incomplete; logs in {run_dir}")
        kpis = analyze(run["trace"], truth_path=run["truth"])
        ecu = run["ecu"]
        scen = kpis.get("scenario") or {}
        result = {**{k: v for k, v in kpis.items() if not isinstance(v, (dict, list))},
                  "scenario": name, "controller": spec["controller"], "set": scen.get("set_id"), "scenario_info": scen,
                  "deadline_misses": ecu["deadline_misses"], "solver_failures": ecu["solver_failures"],
                  "fallback_cycles": ecu["fallback_cycles"], "ecu_cycles": ecu.get("cycles"), "solve_ms_p50": ecu["solve_ms_p50"],
                  "solve_ms_p99": ecu["solve_ms_p99"], "solve_ms_max": ecu["solve_ms_max"],
                  "gate_rejected": run["plant"]["gate"]["rejected_total"], "ok": True, "error": None}
    except Exception as exc:   # a failed run is a row in the table, not the end of the campaign
        text = str(exc).splitlines()[0] if str(exc) else ""
        result = {"scenario": name, "controller": spec["controller"], "ok": False,
                  "error": text if isinstance(exc, RuntimeError) and text else f"{type(exc).__name__}: {text}",
                  "traceback": traceback.format_exc(limit=3)}
    result.update(spec_hash=spec_hash(spec), calibration=spec.get("calibration"), seed=spec.get("seed"),
                  attempts=attempts, host=os.uname().nodename, run_dir=str(run_dir),
                  wall_s=round(time.monotonic() - t0, 2), cpu_s=round(_cpu_s() - cpu0 + forked_cpu_s, 2))
    (run_dir / "result.json").write_text(json.dumps(result, indent=1, default=str))
    (run_dir / ".attempts").unlink(missing_ok=True)
    return result
