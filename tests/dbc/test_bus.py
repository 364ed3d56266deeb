"""The bus layer between real processes: loopback bus, bus-check, recorder."""

import subprocess
import sys
import time

import can
import cantools
import pytest

from dbc import DBC_PATH
from dbc.bus import BusSpecError, open_bus, parse, socketcan_status
from dbc.codec import Packer, Receiver
from tools.bus_check import check


def test_specs_parse_and_bad_specs_say_what_to_do():
    assert parse("socketcan:vcan1") == {"interface": "socketcan", "channel": "vcan1"}
    assert parse("loopback:6000")["channel"] == "ws://127.0.0.1:6000/"
    assert parse("interface=pcan,channel=PCAN_USBBUS1,bitrate=500000") == {
        "interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500000}
    for bad, hint in (("", "empty"), ("serial", "unknown bus spec"), ("loopback:x", "bad loopback port"),
                      ("channel=can0", "needs interface")):
        with pytest.raises(BusSpecError, match=hint):
            parse(bad)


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
