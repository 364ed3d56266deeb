"""The bus layer between real processes: loopback bus, bus-check, recorder."""

import subprocess
import sys
import time

import can
import cantools
import pytest

from dbc import DBC_PATH
from dbc.bus import BusSpecError, open_bus, socketcan_status
from dbc.busenv import parse_spec
from dbc.codec import Packer, Receiver
from tools.bus_check import check


def test_specs_parse_and_bad_specs_say_what_to_do():
    assert parse_spec("socketcan:vcan1").config == {"interface": "socketcan", "channel": "vcan1"}
    loop = parse_spec("loopback:6000")
    assert loop.config["channel"] == "ws://127.0.0.1:6000/" and loop.port == 6000 and loop.kind == "loopback"
    assert parse_spec("interface=pcan,channel=PCAN_USBBUS1,bitrate=500000").config == {
        "interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500000}
    for bad, hint in (("", "empty"), ("serial", "unknown bus spec"), ("loopback:x", "bad loopback port"),
                      ("loopback:99999", "outside 1-65535"), ("channel=can0", "needs interface"),
                      ("interface=pcan,bitrate", "key=value")):
        with pytest.raises(BusSpecError, match=hint):
            parse_spec(bad)


def test_key_value_specs_are_typed_like_python_cans_config_so_false_is_false():
    config = parse_spec("interface=virtual,channel=x,receive_own_messages=False,bitrate=500000,timing=0.5").config
    assert config["receive_own_messages"] is False          # not the (truthy) string "False"
    assert config["bitrate"] == 500000 and config["timing"] == 0.5 and config["channel"] == "x"
    # and python-can gets it so: with receive_own_messages=False a virtual bus does not hear itself
    bus = open_bus("interface=virtual,channel=own-test,receive_own_messages=False")
    try:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert bus.recv(0.05) is None
    finally:
        bus.shutdown()


def test_socketcan_that_is_not_there_is_refused_with_a_reason():
    ok, reason = socketcan_status("vcan_nope")
    assert not ok and ("loopback" in reason or "vcan up" in reason)
    with pytest.raises(BusSpecError):
        open_bus("socketcan:vcan_nope")


def test_bus_check_between_two_processes_loses_nothing(loopback_spec):
    result = check(loopback_spec, duration_s=1.0)
    assert result["sent"] == 200
    assert result["lost"] == 0 and result["rejected"] == 0
    # one round trip is two hops through the loopback server; 50 ms would mean a broken bus,
    # not a slow one (the figure itself is a benchmark: `hil bus-check --bus loopback --json`)
    assert result["rtt_ms_p50"] < 50


def test_recorder_writes_candump_that_python_can_and_cantools_read(loopback_spec, tmp_path):
    trace = tmp_path / "run.log"
    rec = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--bus", loopback_spec, "-o", str(trace)],
                           stderr=subprocess.PIPE, text=True)
    assert "recording" in rec.stderr.readline()
    bus = open_bus(loopback_spec)
    packer = Packer()
    time.sleep(0.3)   # the recorder's websocket is connected before it says "recording"; margin for the server side
    for k in range(20):
        bus.send(packer.pack("ECU_STEER_CMD", {"road_wheel_angle_cmd": 0.001 * k, "ecu_cycle": k}))
        time.sleep(0.002)
    time.sleep(0.3)
    bus.shutdown()
    rec.terminate()
    assert rec.wait(10) == 0
    lines = trace.read_text().splitlines()
    assert len(lines) == 20 and lines[0].startswith("(") and "101#" in lines[0]
    frames = list(can.LogReader(str(trace)))
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    rx = Receiver()
    decoded = [rx.feed(f, now=f.timestamp) for f in frames]
    assert all(d is not None for d in decoded)
    assert [round(db.decode_message(f.arbitration_id, f.data)["ecu_cycle"]) for f in frames] == list(range(20))


def _one_line_rc2(cmd, timeout=120):
    r = subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=timeout)
    lines = [line for line in r.stderr.strip().splitlines() if not line.startswith(("bus auto", "ecu: "))]
    return r.returncode, lines


def test_every_bus_spec_error_is_one_line_with_rc_2():
    for cmd in (["plant.cli", "run", "--bus", "loopback:99999", "--lockstep"],
                ["ecu.cli", "run", "--bus", "loopback:99999", "--lockstep"],
                ["tools.cli", "faults", "--ecu-bus", "loopback:0", "--plant-bus", "loopback"],
                ["tools.cli", "faults", "--ecu-bus", "loopback", "--plant-bus", "loopback", "--spec", "drop=VEH_*:2"]):
        rc, lines = _one_line_rc2(cmd)
        assert rc == 2 and len(lines) == 1, (cmd, lines)
        assert "outside" in lines[0]


def test_a_port_held_by_something_else_is_refused_within_2_s():
    import socket
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        t = time.monotonic()
        with pytest.raises(BusSpecError, match="does not answer as a loopback bus server") as err:
            open_bus(f"loopback:{port}")
        assert time.monotonic() - t < 2.0 and "\n" not in str(err.value)
        rc, lines = _one_line_rc2(["plant.cli", "run", "--bus", f"loopback:{port}", "--lockstep"], timeout=30)
        assert rc == 2 and len(lines) == 1 and "other port" in lines[0]


def _server(port):
    from dbc.busenv import start_loopback_server
    return start_loopback_server(port)


def test_resilient_bus_reconnects_when_the_server_comes_back_and_gives_up_when_not(capsys):
    import io

    from dbc.bus import ResilientBus
    from dbc.busenv import free_port
    port = free_port()
    server = _server(port)
    log = io.StringIO()
    a = ResilientBus(f"loopback:{port}", who="a", give_up_s=3.0, log=log)
    b = open_bus(f"loopback:{port}")
    frame = can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False)
    try:
        b.send(frame)
        assert a.recv(1.0) is not None
        server.kill()
        server.wait()
        t = time.monotonic()
        while not a.down and time.monotonic() - t < 2:
            a.recv(0.05)
        assert a.down and "failed" in log.getvalue() and len(log.getvalue().splitlines()) == 1
        with pytest.raises(can.CanOperationError):
            a.send(frame)
        server = _server(port)                                     # the bus comes back
        while a.down and time.monotonic() - t < 3:
            a.recv(0.05)
        assert not a.down and a.reconnects == 1 and not a.gave_up
        b2 = open_bus(f"loopback:{port}")
        time.sleep(0.2)
        b2.send(frame)
        assert a.recv(1.0) is not None                            # frames flow again
        b2.shutdown()
        server.kill()
        server.wait()
        t = time.monotonic()
        while not a.gave_up and time.monotonic() - t < 6:
            a.recv(0.05)
        assert a.gave_up and 3.0 <= time.monotonic() - t < 4.5
        assert "giving up" in log.getvalue().splitlines()[-1]
        assert a.status()["failures"][0]["cause"].startswith(("WebsocketClosed", "ConnectionResetError", "OSError"))
    finally:
        a.shutdown()
        from dbc.bus import _close
        _close(b)
        if server.poll() is None:
            server.kill()


def test_a_loopback_server_that_cannot_listen_is_one_line_and_nothing_is_left_running():
    import socket

    from dbc.busenv import start_loopback_server
    with socket.socket() as holder:                  # the port is taken by something else
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(BusSpecError, match=f"did not come up on 127.0.0.1:{port}.*cannot listen") as err:
            start_loopback_server(port, timeout_s=20.0)
    assert "\n" not in str(err.value) and "other port" in str(err.value)


def test_auto_takes_vcan0_when_usable_or_brought_up_else_loopback_and_says_which(monkeypatch, capsys):
    from dbc import busenv
    monkeypatch.setattr(busenv, "socketcan_status", lambda channel: (False, "no SocketCAN here"))
    assert busenv.resolve("loopback:7") == "loopback:7"                     # a concrete spec passes through
    assert busenv.resolve("auto") == "loopback"
    assert busenv.resolve("auto", bring_up=lambda channel: (True, f"{channel} brought up"), prefix="hil demo: ") == "socketcan:vcan0"
    assert capsys.readouterr().err.splitlines() == ["bus auto -> loopback (no SocketCAN here)",
                                                    "hil demo: bus auto -> socketcan:vcan0 (vcan0 brought up)"]


def test_a_runs_own_loopback_bus_moves_to_a_free_port_when_the_default_is_taken_at_the_bind(monkeypatch):
    # another run's server took the default port between the check and the bind (two runs starting at once:
    # the replay test failed that way); a run given an explicit port keeps the one-line error
    import socket

    from dbc import loopback
    from tools.session import bus_for_run
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        monkeypatch.setattr(loopback, "DEFAULT_PORT", taken)
        monkeypatch.setattr(loopback, "is_listening", lambda port, *a, **k: False)   # the check saw it free
        with bus_for_run("loopback") as spec:
            assert spec.startswith("loopback:") and spec != f"loopback:{taken}"
            assert parse_spec(spec).port != taken
        with pytest.raises(BusSpecError, match="other port"):
            with bus_for_run(f"loopback:{taken}"):
                pass
