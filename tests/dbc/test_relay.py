"""The loopback server's relay (dbc.relay): every frame reaches every other client, in order, as it
was sent, stamped with the bus time; not back to its sender; a JSON-only client still gets frames;
a client that stops reading holds nobody up. A real server process on a free port."""

import socket
import time

import can
import pytest
from can_remote.client import RemoteClientProtocol
from can_remote.websocket import WebSocket

from dbc import bus, loopback, relay, wsframes
from dbc.busenv import start_loopback_server, stop_server
from tools.session import free_port


@pytest.fixture()
def port(monkeypatch):
    monkeypatch.setenv(loopback.TOKEN_ENV, "relay-test-token")
    port = free_port()
    proc = start_loopback_server(port)
    yield port
    stop_server(proc)


def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + i % 7, data=i.to_bytes(4, "big") + bytes([i % 256] * (i % 5)), is_extended_id=False)


def test_fan_out_reaches_the_others_in_order_not_the_sender(port):
    a, b, c = (bus.open_bus(f"loopback:{port}") for _ in range(3))
    try:
        before = time.time()
        for i in range(300):
            a.send(_frame(i))
        for receiver in (b, c):
            got = [receiver.recv(2.0) for _ in range(300)]
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(f.arbitration_id, bytes(f.data)) for f in map(_frame, range(300))]
            assert all(before <= m.timestamp <= time.time() for m in got)        # the bus time, not the sender's 0.0
            assert [m.timestamp for m in got] == sorted(m.timestamp for m in got)
        assert a.recv(0.2) is None                                         # never back to its sender
        b.send(_frame(7))
        assert bytes(a.recv(2.0).data) == bytes(_frame(7).data) and bytes(c.recv(2.0).data) == bytes(_frame(7).data)
    finally:
        for client in (a, b, c):
            client.shutdown()


def test_a_json_only_client_sends_and_receives(port):
    url = loopback.client_url(port)
    ws = WebSocket(url, ["can.json.v1"])
    proto = RemoteClientProtocol({}, ws)
    assert "Virtual bus channel hil" in proto.channel_info
    other = bus.open_bus(f"loopback:{port}")
    try:
        other.send(_frame(3))
        msg = proto.recv(2.0)
        assert isinstance(msg, can.Message) and bytes(msg.data) == bytes(_frame(3).data) and msg.arbitration_id == 0x103
        proto.send_msg(_frame(4))
        got = other.recv(2.0)
        assert got.arbitration_id == 0x104 and bytes(got.data) == bytes(_frame(4).data)
    finally:
        other.shutdown()
        ws.close()


def test_a_client_that_stops_reading_holds_nobody_up():
    """Straight on RelayClient: a peer that reads nothing while 20 000 frames are delivered (far more
    than its socket buffers hold); delivery never blocks, and the peer later gets them all, in order."""
    here, peer = socket.socketpair()
    here.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    peer.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)

    class _Ws:
        socket = here
    client = relay.RelayClient(_Ws(), binary=True)
    frames = [wsframes.frame_bytes(2, i.to_bytes(4, "big"), mask=False) for i in range(20_000)]
    t0 = time.monotonic()
    for f in frames:
        client.deliver(f)
    assert time.monotonic() - t0 < 5.0 and client.backlog            # queued, not blocked
    want = b"".join(frames)
    got = bytearray()
    peer.settimeout(5.0)
    while len(got) < len(want):
        got += peer.recv(65536)
    assert bytes(got) == want
    here.close()
    peer.close()
