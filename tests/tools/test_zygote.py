"""The per-worker zygote (tools.zygote): run processes forked from it are real separate processes
that behave as `python -m MODULE` would (argv, environment, stdio, exit status, signals), and a
lockstep run forked from it gives the KPIs of the same run started as fresh interpreters."""

import os
import signal
import subprocess
import sys

import psutil
import pytest

from dbc import loopback
from dbc.busenv import free_port, start_loopback_server, stop_server
from tools import zygote


@pytest.fixture
def zyg():
    note = zygote.install()
    assert "forked" in note, note
    yield zygote.active()
    zygote.uninstall()


def test_a_forked_module_gets_its_argv_stdio_and_exit_status(zyg, tmp_path):
    log = tmp_path / "rec.txt"
    with open(log, "w") as fh:
        proc = zygote.popen([sys.executable, "-m", "tools.record", "-o", "x.log", "--no-such-flag"], stdout=fh, stderr=subprocess.STDOUT,
                            text=True)
        assert isinstance(proc, zygote.ForkedProcess)
        assert proc.wait(30) == 2                                   # argparse's usage error, as from a fresh interpreter
    text = log.read_text()
    assert "python -m tools.record: error: unrecognized arguments: --no-such-flag" in text and "RuntimeWarning" not in text
    assert proc.cpu_s is not None and 0 < proc.cpu_s < 5


def test_a_forked_bus_server_is_a_separate_process_that_admits_only_its_environments_token(zyg, tmp_path):
    import can
    port, token = free_port(), loopback.new_token()
    env = dict(os.environ, **{loopback.TOKEN_ENV: token})
    old = os.environ.get(loopback.TOKEN_ENV)
    os.environ[loopback.TOKEN_ENV] = token           # start_loopback_server's child inherits this process's env
    try:
        server = start_loopback_server(port, log_path=tmp_path / "bus.txt", popen=zyg.popen)
    finally:
        os.environ.pop(loopback.TOKEN_ENV) if old is None else os.environ.update({loopback.TOKEN_ENV: old})
    try:
        assert isinstance(server, zygote.ForkedProcess) and server.pid != os.getpid()
        child = psutil.Process(server.pid)
        assert child.name() == "hil-bus" and child.ppid() != os.getpid()        # forked by the zygote, not by us
        with can.Bus(interface="remote", channel=loopback.client_url(port, token)) as a, \
                can.Bus(interface="remote", channel=loopback.client_url(port, token)) as b:
            a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
            msg = b.recv(5.0)
            assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\x01\x02"
        with pytest.raises(AssertionError, match="Unexpected response status"):   # python-can-remote: refused (403)
            can.Bus(interface="remote", channel=loopback.client_url(port, "wrong" + token)).shutdown()
        assert env[loopback.TOKEN_ENV] == token
    finally:
        stop_server(server)
    assert server.returncode == 0                    # SIGTERM is its normal stop
    assert "wrong token" in (tmp_path / "bus.txt").read_text()


def test_killed_forked_process_reports_the_signal_and_no_cpu(zyg, tmp_path):
    with open(tmp_path / "r.txt", "w") as fh:
        proc = zygote.popen([sys.executable, "-m", "tools.record", "--bus", f"loopback:{free_port()}", "-o",
                             str(tmp_path / "t.log")], stdout=fh, stderr=subprocess.STDOUT)
        proc.kill()
        assert proc.wait(30) == -signal.SIGKILL and proc.cpu_s is None
        with pytest.raises(subprocess.TimeoutExpired):
            zygote.popen([sys.executable, "-m", "tools.record", "--bus", f"loopback:{free_port()}", "-o",
                          str(tmp_path / "u.log")], stdout=fh, stderr=subprocess.STDOUT).wait(0.01)


def test_other_commands_and_no_zygote_start_real_interpreters(zyg):
    other = zyg.popen([sys.executable, "-c", "pass"])
    assert isinstance(other, subprocess.Popen) and other.wait(30) == 0
    zygote.uninstall()
    fresh = zygote.popen([sys.executable, "-m", "tools.record", "--help"], stdout=subprocess.DEVNULL)
    assert isinstance(fresh, subprocess.Popen) and fresh.wait(30) == 0


@pytest.mark.slow
def test_a_forked_lockstep_run_equals_the_same_run_from_fresh_interpreters(tmp_path):
    from tools.runspec import make_spec, run_spec
    spec = make_spec("nominal", "planar", scenario_overrides={"duration_s": 3.0})
    fresh = run_spec(spec, str(tmp_path / "fresh"))
    assert zygote.install().startswith("run processes forked")
    try:
        forked = run_spec(spec, str(tmp_path / "forked"))
    finally:
        zygote.uninstall()
    assert fresh["ok"] and forked["ok"], (fresh.get("error"), forked.get("error"))
    kpis = ("collision", "dtc_m", "overshoot_pct", "settling_s", "ay_max_mps2", "y_nrmse_pct", "beta_max_deg", "d_off_m")
    assert [fresh[k] for k in kpis] == [forked[k] for k in kpis]
    assert fresh["ecu_cycles"] == forked["ecu_cycles"] and forked["cpu_s"] > 0.2     # the forked processes' CPU counted


def test_forked_processes_end_when_their_worker_dies():
    """A worker killed mid-run (SIGKILL: no teardown) takes its zygote and so its runs' processes with it."""
    code = ("import os, time\nfrom tools import zygote\nfrom dbc import loopback\n"
            "from dbc.busenv import free_port, start_loopback_server\nzygote.install()\n"
            "os.environ[loopback.TOKEN_ENV] = loopback.new_token()\n"
            "server = start_loopback_server(free_port(), popen=zygote.popen)\nprint(server.pid, flush=True)\ntime.sleep(60)\n")
    worker = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        server = psutil.Process(int(worker.stdout.readline()))
        assert server.name() == "hil-bus" and server.is_running()
        worker.kill()
        worker.wait(10)
        server.wait(10)                              # psutil.TimeoutExpired if it outlived its worker
    finally:
        worker.kill()
        worker.stdout.close()
