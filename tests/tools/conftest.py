"""Fixtures of the tools tests (the trace builder is in synth_trace.py)."""

import pytest
import synth_trace


@pytest.fixture(scope="session")
def synth():
    return synth_trace.build()
