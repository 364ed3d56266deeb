"""The loopback bus's WebSocket (client and server side): python-can-remote's, with buffered reads,
one-step masking and bursts.

python-can-remote reads each WebSocket frame with three or four recv calls (the 2 header bytes, the
mask, the payload), unmasks the payload byte by byte in Python, draws the mask a byte at a time,
and writes every frame with its own sendall. A lockstep campaign run moves ~3,200 frames through the
server and ~1,600 out of each of the ECU and the plant (docs/can-contract.md §5, the loopback bus),
so those per-frame costs were a good part of a run's CPU (tools/run_cpu_bench.py). Here, with the
wire format unchanged (any python-can-remote peer still reads it):

- reads: one recv takes what the socket holds (up to READ_CHUNK) into a buffer and frames are cut
  from it; `wait` is true at once while the buffer holds bytes (select cannot see them);
- masking (client to server, RFC 6455 §5.3: a fresh 32-bit key per frame): the XOR of the payload
  with the repeated key as two integers, not a loop per byte;
- bursts: `send_burst` writes several binary frames with one sendall (the ECU's frames of a
  cycle, the plant's of a step); the receiver cuts them apart like any other frames.

Written here because python-can-remote has none of it; the classes only override its WebSocket
and RemoteBus methods.
"""

import random
import struct

from can_remote.client import RemoteBus, RemoteClientProtocol
from can_remote.protocol import BINARY_MESSAGE_TYPE, BINARY_MSG_STRUCT, IS_BRS, IS_ERROR_FRAME, IS_ESI, IS_EXTENDED_ID, IS_FD, IS_REMOTE_FRAME
from can_remote.websocket import BINARY, WebSocket, WebsocketClosed

READ_CHUNK = 65536                 # bytes one recv may take


def _xor_mask(data, key: bytes) -> bytes:
    """`data` XOR the 4-byte `key` repeated (RFC 6455 §5.3), in one integer operation."""
    n = len(data)
    if n == 0:
        return b""
    reps = key * (n // 4 + 1)
    return (int.from_bytes(data, "little") ^ int.from_bytes(reps[:n], "little")).to_bytes(n, "little")


def frame_bytes(opcode: int, payload, mask: bool) -> bytes:
    """One WebSocket frame (FIN set); masked with a fresh key when `mask` (a client's frames)."""
    n = len(payload)
    if n <= 125:
        head = bytes((0x80 | opcode, n | (0x80 if mask else 0)))
    elif n <= 0xFFFF:
        head = bytes((0x80 | opcode, 126 | (0x80 if mask else 0))) + struct.pack(">H", n)
    else:
        head = bytes((0x80 | opcode, 127 | (0x80 if mask else 0))) + struct.pack(">Q", n)
    if not mask:
        return head + bytes(payload)
    key = random.getrandbits(32).to_bytes(4, "little")
    return head + key + _xor_mask(payload, key)


class BufferedWebSocket(WebSocket):
    """python-can-remote's WebSocket, reading through a buffer (see the module docstring)."""

    def __init__(self, *args, **kwargs):
        self._buf = bytearray()
        self._pos = 0
        super().__init__(*args, **kwargs)

    def buffered(self) -> int:
        """Bytes received and not yet read as frames."""
        return len(self._buf) - self._pos

    def _read_exactly(self, n):
        while len(self._buf) - self._pos < n:
            chunk = self.socket.recv(READ_CHUNK)
            if not chunk:
                raise WebsocketClosed(1006, "Socket closed unexpectedly")
            if self._pos:
                del self._buf[:self._pos]
                self._pos = 0
            self._buf += chunk
        out = self._buf[self._pos:self._pos + n]
        self._pos += n
        return out

    def frame_ready(self) -> bool:
        """A whole frame is in the buffer (read_frame will not block)."""
        buf, pos = self._buf, self._pos
        avail = len(buf) - pos
        if avail < 2:
            return False
        b2 = buf[pos + 1]
        length, need = b2 & 0x7F, 2 + (4 if b2 & 0x80 else 0)
        if length >= 126:
            size = 2 if length == 126 else 8
            if avail < 2 + size:
                return False
            length, need = int.from_bytes(buf[pos + 2:pos + 2 + size], "big"), need + size
        return avail >= need + length

    def wait(self, timeout=None):
        return self._pos < len(self._buf) or super().wait(timeout)

    def read_frame(self):
        b1, b2 = self._read_exactly(2)
        length = b2 & 0x7F
        if length == 126:
            length, = struct.unpack(">H", self._read_exactly(2))
        elif length == 127:
            length, = struct.unpack(">Q", self._read_exactly(8))
        key = bytes(self._read_exactly(4)) if b2 & 0x80 else None
        data = self._read_exactly(length)
        if key is not None:
            data = bytearray(_xor_mask(data, key))
        return b1 & 0xF, data

    def send_frame(self, opcode, data=b""):
        self._write(frame_bytes(opcode, data, self.mask))

    def send_burst(self, payloads) -> None:
        """Binary frames, one per payload, in one write."""
        self._write(b"".join(frame_bytes(BINARY, p, self.mask) for p in payloads))

    def _write(self, raw: bytes) -> None:
        with self._send_lock:
            if not self.closed:
                self.socket.sendall(raw)


def binary_payload(msg) -> bytearray:
    """A can.Message as python-can-remote's binary message (can.binary+json.v1)."""
    flags = ((IS_EXTENDED_ID if msg.is_extended_id else 0) | (IS_REMOTE_FRAME if msg.is_remote_frame else 0)
             | (IS_ERROR_FRAME if msg.is_error_frame else 0) | (IS_FD if msg.is_fd else 0)
             | (IS_BRS if msg.bitrate_switch else 0) | (IS_ESI if msg.error_state_indicator else 0))
    out = bytearray((BINARY_MESSAGE_TYPE,))
    out += BINARY_MSG_STRUCT.pack(msg.timestamp, msg.arbitration_id, msg.dlc, flags)
    out += msg.data
    return out


class LoopbackClientBus(RemoteBus):
    """python-can-remote's RemoteBus on a BufferedWebSocket, with `send_burst`."""

    def __init__(self, channel, **config):
        url = channel if "://" in channel else "ws://" + channel
        websocket = BufferedWebSocket(url, ["can.binary+json.v1", "can.json.v1"])
        self._ws = websocket
        self.remote_protocol = RemoteClientProtocol(config, websocket)
        self.socket = websocket.socket
        self.channel_info = self.remote_protocol.channel_info
        self.channel = channel
        super(RemoteBus, self).__init__(channel)

    def send_burst(self, msgs) -> None:
        """Several frames in one write (in order, as back-to-back sends would put them)."""
        if self.remote_protocol._use_binary:
            self._ws.send_burst([binary_payload(m) for m in msgs])
        else:
            for m in msgs:
                self.send(m)
