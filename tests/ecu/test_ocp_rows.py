"""The planar OCP drops the g-g row (12): the four Kamm circles (17) imply it when all
wheels share one mu (ecu/ocp.py). Check the two facts that argument rests on, on the
model itself: the wheel loads sum to m g, and m |a| <= sum_i |F_i|."""

import numpy as np
import pytest

ca = pytest.importorskip("casadi")

from ecu import layout as L  # noqa: E402
from ecu.calibration import load_vehicle  # noqa: E402
from ecu.models import G, planar  # noqa: E402


def test_kamm_circles_imply_gg():
    veh = load_vehicle()
    lay = L.layout("planar")
    x, u, p = ca.SX.sym("x", lay.nx), ca.SX.sym("u", lay.nu), ca.SX.sym("p", lay.np)
    _, aux = planar(x, u, p, veh)
    f = ca.Function("aux", [x, u, p], [aux["ax"], aux["ay"], ca.vertcat(*aux["fx"]), ca.vertcat(*aux["fy"]),
                                       ca.vertcat(*aux["fz"])])
    rng = np.random.default_rng(0)
    for _ in range(500):
        xv = np.zeros(lay.nx)
        xv[L.VX] = rng.uniform(5.0, 40.0)
        xv[L.VY], xv[L.R], xv[L.DELTA] = rng.normal(0, 1.0), rng.normal(0, 0.5), rng.uniform(-0.5, 0.5)
        xv[L.TB_ACT] = rng.uniform(0.0, 3.0, 4)        # kN m
        pv = np.zeros(lay.np)
        pv[L.P_CALPHA:L.P_CALPHA + 4] = rng.uniform(2e4, 1.2e5, 4)
        pv[L.P_DRIVE] = rng.uniform(0.0, 2000.0)
        ax, ay, fx, fy, fz = (np.array(v).ravel() for v in f(xv, np.zeros(lay.nu), pv))
        assert fz.sum() == pytest.approx(veh.mass_kg * G, rel=1e-12)
        assert veh.mass_kg * np.hypot(ax, ay)[0] <= np.hypot(fx, fy).sum() * (1 + 1e-12)
    # so |F_i| <= mu F_z,i on every wheel (F_z,i >= 0) gives m |a| <= mu m g: the g-g row
    assert "gg" not in dict(lay.path) and "gg" in dict(L.layout("nl-bicycle").path)
