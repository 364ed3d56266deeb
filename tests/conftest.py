"""Shared fixtures: a private loopback bus per test session (its own port, so parallel
sessions and a developer's running demo never share a bus)."""

import pytest


@pytest.fixture(scope="session")
def loopback_spec():
    """A running loopback bus server on a free port; stopped at the end of the session."""
    from dbc.busenv import free_port, start_loopback_server, stop_server
    port = free_port()
    proc = start_loopback_server(port)
    yield f"loopback:{port}"
    stop_server(proc, 10.0)
