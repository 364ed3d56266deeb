"""dbc.wsframes: the loopback bus's buffered WebSocket speaks python-can-remote's wire format both
ways (masked client frames, unmasked server frames), cuts a burst into its frames, and says when a
whole frame is buffered. Over a socket pair: a unit test."""

import socket

import pytest
from can_remote.websocket import BINARY, TEXT, WebSocket

from dbc import wsframes


@pytest.fixture
def pair():
    a, b = socket.socketpair()
    yield a, b
    a.close()
    b.close()


def _payloads(n):
    return [bytes([i % 256]) * (i % 200 + 1) for i in range(n)]      # 1..200 bytes: short and 126-length headers


def test_a_masked_burst_is_read_frame_by_frame_by_python_can_remotes_own_websocket(pair):
    a, b = pair
    ours = wsframes.BufferedWebSocket(None, "can.binary+json.v1", sock=a)
    ours.mask = True                                   # a client's frames are masked (RFC 6455 5.3)
    theirs = WebSocket(None, "can.binary+json.v1", sock=b)
    sent = _payloads(300)
    ours.send_burst(sent)
    assert [bytes(theirs.read()) for _ in sent] == sent


def test_python_can_remotes_masked_frames_are_read_through_the_buffer(pair):
    a, b = pair
    theirs = WebSocket(None, "can.binary+json.v1", sock=a)
    theirs.mask = True
    ours = wsframes.BufferedWebSocket(None, "can.binary+json.v1", sock=b)
    sent = _payloads(50)
    for p in sent:
        theirs.send(bytearray(p))
    theirs.send("a text frame")
    got = [ours.read() for _ in sent]
    assert [bytes(g) for g in got] == sent and all(isinstance(g, bytearray) for g in got)
    assert ours.read() == "a text frame" and ours.buffered() == 0


def test_frame_ready_only_once_the_whole_frame_is_buffered(pair):
    a, b = pair
    ours = wsframes.BufferedWebSocket(None, "can.binary+json.v1", sock=b)
    raw = wsframes.frame_bytes(BINARY, b"x" * 130, mask=True) + wsframes.frame_bytes(TEXT, b"end", mask=False)
    first = len(raw) - 5                                # the 130-byte frame, then 0 of the text frame's 5 bytes
    a.sendall(raw[:3])
    ours._buf += b.recv(3)                              # what one recv would have taken
    assert ours.frame_ready() is False and ours.wait(0) is True       # bytes buffered, but not a whole frame
    a.sendall(raw[3:first])
    assert bytes(ours.read()) == b"x" * 130 and ours.frame_ready() is False
    a.sendall(raw[first:])
    assert ours.read() == "end"


def test_the_mask_is_fresh_per_frame_and_undone_exactly():
    frames = {wsframes.frame_bytes(BINARY, b"\x00" * 8, mask=True)[2:6] for _ in range(50)}
    assert len(frames) > 40                             # a new 32-bit key each time
    for n in (0, 1, 3, 4, 5, 64, 1000):
        data = bytes(range(256)) * 4
        key = b"\x12\x34\x56\x78"
        masked = wsframes._xor_mask(data[:n], key)
        assert masked == bytes(d ^ key[i % 4] for i, d in enumerate(data[:n]))
        assert wsframes._xor_mask(masked, key) == data[:n]
