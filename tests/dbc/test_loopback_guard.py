"""The loopback bus is ours alone (issue #12 item 3): no web UI, no browser Origin, a per-run token;
every refusal logged, the token never in a log. A real server process on a free port."""

import http.client
import subprocess
import sys

import pytest

from dbc import bus, loopback
from tools.session import free_port

TOKEN = "run-token-for-the-test"


@pytest.fixture()
def server(tmp_path, monkeypatch):
    port, log = free_port(), tmp_path / "bus.txt"
    env = {**__import__("os").environ, loopback.TOKEN_ENV: TOKEN}
    proc = subprocess.Popen([sys.executable, "-m", "dbc.loopback", "--port", str(port), "--idle-exit-s", "-1", "--log", str(log)],
                            stdout=subprocess.PIPE, text=True, env=env)
    assert "ready" in proc.stdout.readline()
    yield port, log
    proc.terminate()
    proc.wait(10)


def _upgrade(port, path, origin=None):
    conn = http.client.HTTPConnection(loopback.HOST, port, timeout=3)
    headers = {"Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
               "Sec-WebSocket-Version": "13", "Sec-WebSocket-Protocol": "can.json.v1"}
    if origin:
        headers["Origin"] = origin
    conn.request("GET", path, headers=headers)
    status = conn.getresponse().status
    conn.close()
    return status


def test_token_origin_and_web_ui(server, monkeypatch):
    port, log = server
    monkeypatch.delenv(loopback.TOKEN_ENV, raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(log.parent))           # no token file either
    with pytest.raises(bus.BusSpecError, match="refused this client"):
        bus.open_bus(f"loopback:{port}")
    monkeypatch.setenv(loopback.TOKEN_ENV, "not-the-token")
    with pytest.raises(bus.BusSpecError, match="wrong or missing token"):
        bus.open_bus(f"loopback:{port}")
    monkeypatch.setenv(loopback.TOKEN_ENV, TOKEN)
    client = bus.open_bus(f"loopback:{port}")
    assert TOKEN not in str(client.channel_info) and TOKEN not in str(client.channel)
    client.shutdown()
    conn = http.client.HTTPConnection(loopback.HOST, port, timeout=3)
    conn.request("GET", "/")
    assert conn.getresponse().status == 404                         # no web UI
    assert _upgrade(port, f"/{loopback.TOKEN_PATH}{TOKEN}", origin="http://evil.example") == 403
    assert _upgrade(port, f"/{loopback.TOKEN_PATH}{TOKEN}") == 101
    text = log.read_text()
    assert text.count("refused a client") == 4
    for reason in ("missing token", "wrong token", "no web UI", "browser Origin 'http://evil.example'"):
        assert reason in text
    assert TOKEN not in text and "not-the-token" not in text


def test_server_without_a_handed_token_leaves_its_own_for_this_user(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.delenv(loopback.TOKEN_ENV, raising=False)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dbc.loopback", "--port", str(port), "--idle-exit-s", "-1"],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert "ready" in proc.stdout.readline()
        path = loopback.token_path(port)
        assert path.stat().st_mode & 0o777 == 0o600 and len(path.read_text()) > 20
        client = bus.open_bus(f"loopback:{port}")            # finds it there
        client.shutdown()
    finally:
        proc.terminate()
        proc.wait(10)
    assert not loopback.token_path(port).exists()           # removed when the server stops


def test_redact():
    assert loopback.redact(f"ws://127.0.0.1:1/{loopback.TOKEN_PATH}abc-DEF_1 x") == f"ws://127.0.0.1:1/{loopback.TOKEN_PATH}<token> x"
