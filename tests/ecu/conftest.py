"""Shared fixtures: every solver is built once per cache key (session scope) into the
shared cache ($HIL_CACHE_DIR, default ~/.cache/hil-nmpc), then loaded once per session."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest  # noqa: E402

from ecu.controller import CONTROLLERS, Controller  # noqa: E402


@pytest.fixture(scope="session")
def controllers():
    return {name: Controller.load(name, build_if_missing=True, progress=True) for name in CONTROLLERS}
