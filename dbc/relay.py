"""The loopback server's hot path: each client's frames relayed, as they are, to every other client.

python-can-remote's own server gives each client a python-can virtual bus and a sending thread:
every frame is decoded into a can.Message, deep-copied once per receiver, queued, and re-encoded
by each receiver's thread. At the ~1100 frames/s of a lockstep run that costs the server about as
much CPU as the plant's own simulation, which kept two campaign runs from fitting on two cores.
Here a client's receiving thread re-stamps the frame's timestamp (as the virtual bus did: the time
the server put it on the bus) and writes the same bytes, framed once, to the other clients' sockets.
The wire format is python-can-remote's (can.binary+json.v1, or can.json.v1 for a client that only
speaks JSON), so its RemoteBus is the client, unchanged. A receiver that cannot take a frame at once
(its socket buffer full: a stalled process) gets a backlog drained by a thread of its own, so one
slow client never holds up the bus.
"""

import json
import socket
import struct
import threading
import time
from collections import deque

from can_remote.protocol import BINARY_MESSAGE_TYPE, BINARY_MSG_STRUCT, IS_EXTENDED_ID, IS_REMOTE_FRAME
from can_remote.websocket import BINARY, TEXT, WebsocketClosed, get_accept_key

from dbc.wsframes import BufferedWebSocket, frame_bytes

BINARY_PROTOCOL, JSON_PROTOCOL = "can.binary+json.v1", "can.json.v1"
_STAMP = struct.Struct(">d")         # the frame's timestamp, right after its type byte
_HEADER_LEN = 1 + BINARY_MSG_STRUCT.size


def _json_message(binary: bytes) -> str:
    """A binary CAN frame as python-can-remote's JSON 'message' event (for a JSON-only client)."""
    timestamp, arb_id, dlc, flags = BINARY_MSG_STRUCT.unpack_from(binary, 1)
    return json.dumps({"type": "message", "payload": {
        "timestamp": timestamp, "arbitration_id": arb_id, "is_extended_id": bool(flags & IS_EXTENDED_ID),
        "is_remote_frame": bool(flags & IS_REMOTE_FRAME), "is_error_frame": bool(flags & 0x4), "dlc": dlc,
        "data": list(binary[_HEADER_LEN:])}})


def _binary_message(payload: dict) -> bytearray:
    """python-can-remote's JSON 'message' payload as its binary frame."""
    data = bytes(payload.get("data") or ())
    flags = ((IS_EXTENDED_ID if payload.get("is_extended_id") else 0) | (IS_REMOTE_FRAME if payload.get("is_remote_frame") else 0)
             | (0x4 if payload.get("is_error_frame") else 0))
    out = bytearray((BINARY_MESSAGE_TYPE,))
    out += BINARY_MSG_STRUCT.pack(0.0, int(payload["arbitration_id"]), int(payload.get("dlc", len(data))), flags)
    return out + data


class RelayClient:
    """One client on the shared bus: its socket, the lock that orders writes to it, a backlog."""

    def __init__(self, websocket: BufferedWebSocket, binary: bool):
        self.ws = websocket
        self.sock = websocket.socket
        self.binary = binary
        self.lock = threading.Lock()
        websocket._send_lock = self.lock        # the library's own writes (PONG, CLOSE) take the same lock
        self.backlog = deque()
        self.dead = False
        self._drainer = None

    def deliver(self, frame: bytes) -> None:
        """Write one framed message without blocking; what does not fit waits in the backlog, in order."""
        with self.lock:
            if self.dead:
                return
            if self.backlog:
                self.backlog.append(frame)
                return
            try:
                sent = self.sock.send(frame, socket.MSG_DONTWAIT)
            except BlockingIOError:
                sent = 0
            except OSError:
                self.dead = True
                return
            if sent < len(frame):
                self.backlog.append(frame[sent:])
                if self._drainer is None or not self._drainer.is_alive():
                    self._drainer = threading.Thread(target=self._drain, name="relay-drain", daemon=True)
                    self._drainer.start()

    def _drain(self) -> None:
        """A slow receiver's backlog, written blocking (only this client's thread waits)."""
        while True:
            with self.lock:
                if self.dead or not self.backlog:
                    return
                chunk = b"".join(self.backlog)
                self.backlog.clear()
            try:
                self.sock.sendall(chunk)          # outside the lock: senders keep appending meanwhile
            except OSError:
                with self.lock:
                    self.dead = True
                return


class RelayBus:
    """The shared bus: who is on it, and the fan-out of a frame to all but its sender."""

    def __init__(self, channel: str):
        self.channel_info = f"Virtual bus channel {channel}"     # what python-can's virtual bus reported
        self.clients = []            # RelayClient, replaced (never mutated) so fan-out reads it without a lock
        self._lock = threading.Lock()

    def join(self, client: RelayClient) -> None:
        with self._lock:
            self.clients = [*self.clients, client]

    def leave(self, client: RelayClient) -> None:
        with self._lock:
            self.clients = [c for c in self.clients if c is not client]

    def fan_out(self, sender: RelayClient, frames: list) -> None:
        """Stamp each frame (a binary message) with the bus time and hand them, in one write per
        receiver, to every other client."""
        for binary in frames:
            _STAMP.pack_into(binary, 1, time.time())
        framed = json_framed = None
        for client in self.clients:
            if client is sender:
                continue
            if client.binary:
                framed = framed or b"".join(frame_bytes(BINARY, b, mask=False) for b in frames)
                client.deliver(framed)
            else:
                json_framed = json_framed or b"".join(frame_bytes(TEXT, _json_message(b).encode(), mask=False) for b in frames)
                client.deliver(json_framed)


def serve_client(handler, bus: RelayBus) -> None:
    """Complete the WebSocket upgrade `handler` has admitted, answer the bus request, then relay
    this client's frames until it goes (python-can-remote's handshake and wire format)."""
    offered = [p.strip() for p in handler.headers.get("Sec-WebSocket-Protocol", JSON_PROTOCOL).split(",")]
    protocol = BINARY_PROTOCOL if BINARY_PROTOCOL in offered else JSON_PROTOCOL
    handler.send_response(101)
    handler.send_header("Upgrade", "WebSocket")
    handler.send_header("Connection", "Upgrade")
    handler.send_header("Sec-WebSocket-Accept", get_accept_key(handler.headers["Sec-WebSocket-Key"]))
    handler.send_header("Sec-WebSocket-Protocol", protocol)
    handler.end_headers()
    ws = BufferedWebSocket(None, protocol, sock=handler.request)
    client = RelayClient(ws, protocol == BINARY_PROTOCOL)
    try:
        request = json.loads(ws.read())
        if not isinstance(request, dict) or request.get("type") != "bus_request":
            ws.close(1002, "the first message must be a bus_request")
            return
        ws.send(json.dumps({"type": "bus_response", "payload": {"channel_info": bus.channel_info}}))
        bus.join(client)
        _relay(ws, client, bus)
    except (WebsocketClosed, OSError, ValueError, UnicodeDecodeError):
        pass                                       # the client went (or spoke no protocol): it leaves the bus
    finally:
        bus.leave(client)
        with client.lock:
            client.dead = True
        try:
            ws.close()
        except OSError:
            pass


def _relay(ws: BufferedWebSocket, client: RelayClient, bus: RelayBus) -> None:
    """The frames of one read (a sender's burst: dbc.wsframes) go out together, one write per receiver."""
    batch = []
    while True:
        data = ws.read()                           # raises WebsocketClosed when the client closes
        if isinstance(data, bytearray):
            if len(data) >= _HEADER_LEN and data[0] == BINARY_MESSAGE_TYPE:
                batch.append(data)
            if batch and not ws.frame_ready():     # the burst is read: out with it
                bus.fan_out(client, batch)
                batch = []
            continue
        if batch:
            bus.fan_out(client, batch)
            batch = []
        event = json.loads(data)
        if isinstance(event, dict) and event.get("type") == "message" and isinstance(event.get("payload"), dict):
            bus.fan_out(client, [_binary_message(event["payload"])])
        elif isinstance(event, dict) and event.get("type") in ("periodic_start", "periodic_stop"):
            ws.send(json.dumps({"type": "error", "payload": "periodic sends are not offered by this bus; send each frame"}))
