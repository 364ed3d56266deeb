"""Shared fixtures: a private loopback bus per test session (its own port, so parallel
sessions and a developer's running demo never share a bus)."""

import socket

import pytest


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def loopback_spec():
    """A running loopback bus server on a free port; stopped at the end of the session."""
    import subprocess
    import sys
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dbc.loopback", "--port", str(port), "--idle-exit-s", "-1"],
                            stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert "ready" in line, line
    yield f"loopback:{port}"
    proc.terminate()
    proc.wait(10)
