"""The campaign on Dask: a real `dask scheduler` and two `dask worker` processes on 127.0.0.1
against the LocalCluster, a worker killed mid-campaign, Ctrl-C and resume, a refused run.
Short lockstep runs (3 s of driving, ~1.5 s each) of the planar controller only."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import psutil
import pytest

from dbc.busenv import free_port
from plant.scenario import load_scenario

pytestmark = pytest.mark.slow
PY = sys.executable
KPIS = ("collision", "dtc_m", "overshoot_pct", "settling_s", "ay_max_mps2", "y_nrmse_pct", "beta_max_deg")


def _scenario(tmp_path: Path, name: str, **changes) -> str:
    lines = []
    for line in Path(load_scenario("nominal").path).read_text().splitlines():
        key = line.split("=")[0].strip()
        lines.append(f"{key} = {changes[key]}" if key in changes else line)
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _six(tmp_path: Path) -> str:
    runs = [dict(mu=mu, speed_kph=v) for mu in (0.9, 0.6) for v in (80.0, 90.0, 100.0)]
    return ",".join(_scenario(tmp_path, f"s{i}", duration_s=3.0, **r) for i, r in enumerate(runs))


def _cmdline(proc) -> str:
    """A process's command line, or "" when it has just exited (a run's process may end any moment)."""
    try:
        return " ".join(proc.cmdline())
    except psutil.Error:
        return ""


def _is_plant(proc) -> bool:
    """A run's plant: `python -m plant.cli`, or forked from the worker's zygote (named hil-plant)."""
    try:
        return proc.name() == "hil-plant" or " -m plant.cli " in _cmdline(proc)   # not the zygote: it preloads plant.cli
    except psutil.Error:
        return False


def _alive_from_pid_files(out: Path) -> list:
    """The run processes (tools.session's pid files) still running: forked ones carry no run path."""
    alive = []
    for pids in out.glob("runs/*/.pids"):
        for line in pids.read_text().splitlines():
            pid, started = int(line.split()[0]), float(line.split()[1])
            try:
                if abs(psutil.Process(pid).create_time() - started) < 0.01:
                    alive.append((pids.parent.name, pid))
            except psutil.Error:
                pass
    return alive


def _hil(*args, **kw):
    return subprocess.Popen([PY, "-m", "tools.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _by_run(out: Path) -> dict:
    frame = pd.read_parquet(out / "results.parquet")
    return {row["scenario"]: row for row in frame.to_dict("records")}


@pytest.fixture
def dask_cluster(tmp_path):
    """A scheduler and two single-thread workers, each its own process group (cleaned up after)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="1")
    logs = [open(tmp_path / f"dask{i}.log", "w") for i in range(3)]
    procs = [subprocess.Popen([PY, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=logs[0], stderr=subprocess.STDOUT, env=env, start_new_session=True)]
    time.sleep(2.0)
    for i in (1, 2):
        procs.append(subprocess.Popen([PY, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1", "--nthreads", "1",
                                       "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"],
                                      stdout=logs[i], stderr=subprocess.STDOUT, env=env, start_new_session=True))
    from distributed import Client
    with Client(address, timeout=30) as client:
        client.wait_for_workers(2, timeout=60)
    yield address, procs[1:]
    for proc in reversed(procs):
        try:
            os.killpg(proc.pid, signal.SIGKILL)     # the worker's group: its runs' processes too
        except ProcessLookupError:
            pass
        proc.wait(10)
    for log in logs:
        log.close()


def test_external_cluster_equals_local_cluster_run_by_run_and_survives_a_killed_worker(tmp_path, dask_cluster):
    address, workers = dask_cluster
    scenarios = _six(tmp_path)
    local = _hil("campaign", "--scenarios", scenarios, "--controllers", "planar", "--workers", "2",
                 "-o", str(tmp_path / "local"), "--json")
    out, err = local.communicate(timeout=300)
    assert local.returncode == 0, err[-2000:]
    summary = json.loads(out)
    assert set(summary) == {"runs", "failed", "wall_s", "runs_per_s", "workers", "results", "table"}
    assert summary["runs"] == 6 and summary["failed"] == 0 and summary["workers"] == 2 and summary["runs_per_s"] > 0
    assert err.count("forked from this worker's zygote") == 2, err[-2000:]

    remote = _hil("campaign", "--scenarios", scenarios, "--controllers", "planar", "--scheduler", address,
                  "-o", str(tmp_path / "remote"), "--json")
    victim = psutil.Process(workers[0].pid)
    deadline = time.monotonic() + 120
    while not any(_is_plant(c) for c in victim.children(recursive=True)):
        assert time.monotonic() < deadline, "no run started on the first worker"
        time.sleep(0.05)
    victim.kill()                                    # dies in the middle of a run
    out, err = remote.communicate(timeout=300)
    assert remote.returncode == 0, err[-2000:]
    assert err.count("forked from this worker's zygote") == 2, err[-2000:]       # --no-nanny workers: not daemonic
    summary = json.loads(out)
    assert summary["runs"] == 6 and summary["failed"] == 0
    assert "its worker died; retried (ok)" in err
    a, b = _by_run(tmp_path / "local"), _by_run(tmp_path / "remote")
    assert set(a) == set(b) == {f"s{i}" for i in range(6)}
    assert sorted(r["attempts"] for r in b.values()) == [1, 1, 1, 1, 1, 2]
    for name in a:                                  # lockstep is deterministic: identical KPIs
        assert a[name]["spec_hash"] == b[name]["spec_hash"]
        assert [a[name][k] for k in KPIS] == [b[name][k] for k in KPIS], name


def test_ctrl_c_stops_cleanly_and_the_campaign_resumes(tmp_path):
    scenarios = _six(tmp_path)
    out = tmp_path / "c"
    args = ("campaign", "--scenarios", scenarios, "--controllers", "planar", "--workers", "1", "-o", str(out), "--json")
    first = _hil(*args)
    deadline = time.monotonic() + 120
    while not (out / "results.parquet").exists():
        assert time.monotonic() < deadline and first.poll() is None, "no run finished"
        time.sleep(0.05)
    first.send_signal(signal.SIGINT)
    _, err = first.communicate(timeout=60)
    assert first.returncode == 130, err[-2000:]
    assert "interrupted" in err and "resume" in err
    time.sleep(1.0)
    left = [p for p in psutil.process_iter(["cmdline"]) if str(out) in " ".join(p.info["cmdline"] or ())]
    assert not left, [p.info["cmdline"] for p in left]
    assert list(out.glob("runs/*/.pids")), "no run recorded its processes"
    assert not _alive_from_pid_files(out)
    done_before = len(pd.read_parquet(out / "results.parquet").query("ok"))
    assert 1 <= done_before < 6
    again = _hil(*args)
    stdout, err = again.communicate(timeout=300)
    assert again.returncode == 0, err[-2000:]
    summary = json.loads(stdout)
    assert summary["runs"] == 6 and summary["failed"] == 0
    table = pd.read_parquet(out / "results.parquet")
    assert len(table) == 6 and table["ok"].all() and table["spec_hash"].is_unique
    assert len(json.loads((out / "results.json").read_text())["runs"]) == 6


def test_a_refused_run_reports_the_plants_message(tmp_path):
    refused = _scenario(tmp_path, "c2_12", duration_s=3.0, c2=12.0)       # the DBC carries c2 <= 10.23
    proc = _hil("campaign", "--scenarios", refused, "--controllers", "planar", "--workers", "1",
                "-o", str(tmp_path / "r"), "--json")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and json.loads(out)["failed"] == 1
    run = json.loads((tmp_path / "r" / "results.json").read_text())["runs"][0]
    assert run["error"].startswith("plant run: scenario c2_12 does not fit the bus contract")
    assert "c2=12.0" in run["error"] and "run incomplete" not in run["error"]
    assert "c2=12.0" in (tmp_path / "r" / "report.md").read_text()


def test_a_small_monte_carlo_reproduces_from_its_seed(tmp_path):
    base = _scenario(tmp_path, "mcbase", duration_s=3.0)
    spec = tmp_path / "mc.toml"
    spec.write_text(f'base = "{base}"\ncontrollers = ["planar"]\n[uncertain]\n'
                    'mass_kg = { dist = "normal", mean = 1.0, sd = 0.05 }\n'
                    'friction_scale = { dist = "uniform", low = 0.5, high = 1.0 }\n')
    outs = []
    for name in ("a", "b"):
        proc = _hil("montecarlo", str(spec), "--samples", "2", "--seed", "5", "--workers", "1", "-o", str(tmp_path / name),
                    "--json")
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-2000:]
        outs.append(json.loads(out))
    for summary in outs:
        planar = summary["controllers"]["planar"]
        assert {"collision_prob", "ci95_low", "ci95_high", "dtc_m_p05"} <= set(planar)
        assert planar["runs"] == 2 and planar["ci95_low"] <= planar["collision_prob"] <= planar["ci95_high"]
    assert outs[0]["controllers"] == outs[1]["controllers"]
    a, b = (pd.read_parquet(tmp_path / n / "results.parquet").set_index("spec_hash") for n in ("a", "b"))
    assert sorted(a.index) == sorted(b.index)
    assert a.loc[b.index, ["p_mass_kg", "p_mu_ref_y", *KPIS]].equals(b[["p_mass_kg", "p_mu_ref_y", *KPIS]])
    assert a["p_mass_kg"].nunique() == 2                 # two different draws, both reproduced
    assert (tmp_path / "a" / "dtc_hist.png").stat().st_size > 0 and "95 %" in (tmp_path / "a" / "report.md").read_text()
