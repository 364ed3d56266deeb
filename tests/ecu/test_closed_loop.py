"""Closed loop against the plant model (plant.vehicle, in one process): the nominal lane change clears the lead vehicle, the
integrated NMPC never fails a solve and beats both bicycle baselines on DTC."""

import pytest

from tools.closed_loop import run


@pytest.fixture(scope="module")
def results(controllers):
    return {name: run(name, "nominal", controller=ctrl) for name, ctrl in controllers.items()}


def test_planar_nominal_avoids_the_lead(results):
    r = results["planar"]
    assert not r["collision"]
    assert r["dtc_m"] > 0.0
    assert r["infeasible"] == 0
    assert r["overshoot_pct"] < 5.0


def test_planar_beats_baselines_on_dtc(results):
    assert results["planar"]["dtc_m"] > results["nl-bicycle"]["dtc_m"]
    assert results["planar"]["dtc_m"] > results["lin-bicycle"]["dtc_m"]


def test_kpis_are_reported(results):
    for r in results.values():
        for k in ("solve_ms_p50", "solve_ms_p99", "solve_ms_max", "iterations_max", "infeasible", "solves",
                  "dtc_m", "overshoot_pct", "collision", "y_rms_m"):
            assert k in r
