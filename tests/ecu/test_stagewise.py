"""The stage-wise preparation (ecu.stagewise) is the whole-horizon linearisation of the NLP of
ecu.ocp, entry by entry and with the same sparsity, at a point away from any solution."""

import numpy as np
import pytest

from ecu import layout as L


@pytest.mark.parametrize("name", ["planar", "nl-bicycle", "lin-bicycle"])
def test_stagewise_prep_equals_the_whole_horizon_derivatives(name):
    ca = pytest.importorskip("casadi")
    from ecu.ocp import rti_functions
    prep, _, cost_gradient, nlp = rti_functions(name)
    lay, W, P = nlp["layout"], nlp["w"], nlp["p"]
    jr = ca.jacobian(nlp["residuals"], W)
    whole = ca.Function("whole", [W, P], [2 * ca.mtimes(jr.T, jr), ca.gradient(nlp["f"], W),
                                          ca.jacobian(nlp["g"], W), nlp["g"], nlp["f"]])
    rng = np.random.default_rng(3)
    w = rng.normal(scale=0.1, size=lay.nw)
    for k in range(lay.N + 1):
        w[lay.x_index(k)] = 22.0 + rng.normal()          # vx, away from the singular 0
    p = np.abs(rng.normal(size=lay.np))
    p[L.P_CALPHA:L.P_CALPHA + 4] = 6e4
    p[L.P_MU] = 0.8
    h0, g0, a0, c0, f0 = whole(w, p)
    h, grad, a, lba, uba, lbx, ubx, f = prep(w, p)
    for mine, ref in ((h, h0), (a, a0)):
        assert ca.DM(mine).sparsity() == ca.DM(ref).sparsity()
        np.testing.assert_allclose(np.array(ca.DM(mine).nonzeros()), np.array(ca.DM(ref).nonzeros()), rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(np.array(grad).ravel(), np.array(g0).ravel(), rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(np.array(cost_gradient(w, p)).ravel(), np.array(grad).ravel(), rtol=0, atol=0)
    lbg, ubg = lay.g_bounds()
    np.testing.assert_allclose(np.array(uba).ravel(), ubg - np.array(c0).ravel(), rtol=1e-13, atol=1e-12)
    assert float(f) == pytest.approx(float(f0), rel=1e-12)
    lbw, _ = lay.w_bounds()
    np.testing.assert_array_equal(np.array(lbx).ravel(), lbw - w)
