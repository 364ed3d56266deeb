"""Shared fixtures of the plant tests: the default sedan and a helper to build a simulation."""

import dataclasses

import pytest

from plant.params import load_vehicle_params
from plant.scenario import load_scenario
from plant.vehicle import VehicleSim


@pytest.fixture(scope="session")
def params():
    return load_vehicle_params()


@pytest.fixture(scope="session")
def nominal():
    return load_scenario("nominal")


@pytest.fixture
def make_sim(params, nominal):
    """make_sim(speed_mps=None, mu=None, wind_mps=None, params=None, **kw) -> VehicleSim on the nominal scenario."""
    def _make(speed_mps=None, mu=None, wind_mps=None, params_override=None, scenario=None, **kw):
        sc = scenario or nominal
        changes = {}
        if speed_mps is not None:
            changes["speed_set_mps"] = float(speed_mps)
        if mu is not None:
            changes["mu"] = float(mu)
        if wind_mps is not None:
            changes["wind_speed_mps"] = float(wind_mps)
        if changes:
            sc = dataclasses.replace(sc, **changes)
        return VehicleSim(params_override or params, sc, **kw)
    return _make
