"""The SQP real-time iteration split into its preparation (C `prep`) and feedback (C `qp`)
phases (ecu.ocp.rti_functions, ecu.controller):
- on one snapshot, prepare + feedback is one step of CasADi's sqpmethod (interpreted), cycle
  after cycle of a closed loop against the plant model: the same step to 1e-6 with both QPs
  solved tightly (the generated QP boxes only the bounded variables, CasADi's all of them
  with +-1e8 stand-ins, so at the working tolerance their IPM paths stop at different points;
  ecu/codegen_patch.py patch 7);
- each call of a generated function writes its own answer (the generated QP uses the caller's
  pointer arrays as scratch and once overwrote our bound output pointers, so from the second
  call on the step went elsewhere: the closed-loop test caught it);
- feedback on a newer snapshot than the preparation's: the plan starts at the new x_0, the
  cost gradient is the one with the new snapshot's reference, and the step satisfies the
  dynamics as linearised in the preparation."""

import dataclasses

import numpy as np
import pytest
from ecu_cases import scenario, state

from ecu import layout as L
from ecu.layout import TS


@pytest.mark.parametrize("name", ["planar", "nl-bicycle"])
def test_prepare_plus_feedback_is_one_sqpmethod_step_over_a_closed_loop(controllers, name):
    pytest.importorskip("casadi")
    from ecu.ocp import sqp_rti_solver
    from tools.closed_loop import _load_plant
    tight = 1e-8                          # HPIPM reaches 1e-8 in ~8 iterations, not 1e-9 (max iterations)
    ctrl, (solver, _) = controllers[name], sqp_rti_solver(name, qp_tol=tight)
    sim, info = _load_plant("nominal")
    ctrl.reset()
    c, lay = ctrl._c, ctrl.layout
    for k in range(12):
        st = sim.measurement(k)
        res = ctrl.solve(st, info)        # the loop runs on the working tolerance
        assert res.ok
        c.set_qp_tolerance(tight, 100)    # the same prepared QP again, solved tightly
        try:
            rc, status, _, _ = c.run_qp()
        finally:
            c.set_qp_tolerance()
        assert rc == 0 and status == 0
        ref = solver(x0=c.w0, p=c.p, lbx=c.lbx, ubx=c.ubx, lbg=c.lbg, ubg=c.ubg)
        assert solver.stats()["success"] or solver.stats()["return_status"] == "Maximum_Iterations_Exceeded"
        x, x_ref = c.w0 + c.dw, np.array(ref["x"]).ravel()
        # the road-wheel angle plan (the command) to 1e-6 rad; the brake-torque rates (kN m/s) to 5e-3,
        # 0.07 % of their 7 kN m/s limit; the rest of w (rad, m, kN m) to 2e-4. The brake rates are the
        # QP's flattest directions: priced by an L1 term and a quadratic one at Bryson's 3000 N m (retune 3),
        # two IPMs at 1e-8 stop up to 1.9e-3 kN m/s apart there (measured over this loop), both 1.6e-3 from
        # qpOASES's active-set answer with the earlier weights; everything else agreed to 6.8e-5 (tb_cal).
        # A wrong box or bound moves the plan far more (a copy without the Tb_cal bounds: 7.3e-4 rad)
        # The last interval's brake rates (and the terminal torques they move) are priced only by the rate
        # weight and the terminal quadratic: with the rate weight at 1e-8 (retune 4) they are the flattest
        # directions of all, and the two IPMs stop up to 7.2e-3 kN m/s (mu0 100) / 1.04e-2 (mu0 30) apart
        # there, while every other brake rate agrees to 4.8e-7. Those last rates are held to what moves the
        # torque by 1 N m over the interval (1e-3 kN m / TS = 2.9e-2 kN m/s, 0.4 % of the limit); x_N's
        # torques to 1e-3 kN m.
        steer = [lay.x_index(j) + L.DELTA for j in range(lay.N + 1)]
        rates = np.zeros(x.size, bool)
        for j in range(lay.N):
            rates[lay.u_index(j) + 1:lay.u_index(j) + len(lay.controls)] = True   # d_tb_* (none for a bicycle)
        last_rates, terminal = np.zeros(x.size, bool), np.zeros(x.size, bool)
        if lay.has_brakes:
            last_rates[lay.u_index(lay.N - 1) + 1:lay.u_index(lay.N - 1) + len(lay.controls)] = True
            terminal[lay.x_index(lay.N) + L.TB.start:lay.x_index(lay.N) + L.TB.stop] = True
        flat = last_rates | terminal
        np.testing.assert_allclose(x[steer], x_ref[steer], rtol=0, atol=1e-6)
        np.testing.assert_allclose(x[last_rates], x_ref[last_rates], rtol=0, atol=1e-3 / TS)
        np.testing.assert_allclose(x[terminal], x_ref[terminal], rtol=0, atol=1e-3)
        np.testing.assert_allclose(x[rates & ~flat], x_ref[rates & ~flat], rtol=0, atol=5e-3)
        np.testing.assert_allclose(x[~rates & ~flat], x_ref[~rates & ~flat], rtol=0, atol=2e-4)
        angle, tb = ctrl.command(1)
        sim.set_command(angle, tb)
        for _ in range(35):
            sim.step()


def test_each_qp_call_writes_its_own_answer(controllers):
    """Problems A, B, A: the answers to A agree, and B's differs (the bound output pointers
    survive each call)."""
    ctrl = controllers["planar"]
    ctrl.reset()
    ctrl.solve(state(), scenario())
    c = ctrl._c
    outs = []
    for st in (state(vx=24.0, y=0.3), state(vx=26.0, y=-0.4, r=0.05), state(vx=24.0, y=0.3)):
        ctrl.prepare(st, scenario())
        c.dlbx[:15] = c.dubx[:15] = 0.0
        rc, status, _, _ = c.run_qp()
        assert rc == 0 and status == 0
        outs.append(c.dw.copy())
    np.testing.assert_array_equal(outs[0], outs[2])
    assert np.max(np.abs(outs[0] - outs[1])) > 1e-3


def test_feedback_on_a_newer_snapshot(controllers):
    ctrl = controllers["planar"]
    lay, c = ctrl.layout, ctrl._c
    sc = scenario()
    ctrl.reset()
    ctrl.solve(state(x=70.0), sc)
    older = state(x=70.0 + 24.8 * 0.035, y=0.05, r=0.01)
    newer = dataclasses.replace(older, x_m=older.x_m + 0.25, y_m=0.06, yaw_rate_radps=0.012, vx_mps=24.9)
    ctrl.prepare(older, sc)
    w_lin, grad_prep = c.w0.copy(), c.grad.copy()
    raw = ctrl.solve_c(newer, sc)
    # the cost (the reference along the horizon) is the tick's: its gradient re-evaluated with the tick's p
    np.testing.assert_allclose(c.p_tick, ctrl.parameters(newer, sc), rtol=1e-12, atol=1e-12)
    import casadi as ca

    from ecu.ocp import rti_functions
    prep, _, cost_gradient, _ = rti_functions("planar")
    np.testing.assert_allclose(c.grad, np.array(cost_gradient(w_lin, c.p_tick)).ravel(), rtol=1e-10, atol=1e-10)
    assert np.max(np.abs(c.grad - grad_prep)) > 1e-3
    command = ctrl.first_command(raw)
    res = ctrl.finish(raw)
    assert res.ok and command is not None
    np.testing.assert_allclose(c.x[:lay.nx], ctrl.measured_x0(newer), atol=1e-6)   # the plan starts at the tick's state (IPM tolerance)
    assert not np.allclose(w_lin[:lay.nx], c.x[:lay.nx])
    i = lay.x_index(1)
    assert command[0] == pytest.approx(c.x[i + L.DELTA])
    # the step satisfies the dynamics linearised at the preparation's point: A dw within the prepared bounds
    a = np.array(ca.DM(prep.sparsity_out(2), c.a).full())
    eq = np.isclose(c.lba, c.uba)
    np.testing.assert_allclose((a @ c.dw)[eq], c.lba[eq], atol=1e-6)
    # and on the same snapshot in both phases the result is the one-shot solve's
    warm = ctrl._warm.copy()
    ctrl.prepare(newer, sc)
    split = ctrl.finish(ctrl.solve_c(newer, sc))
    x_split = c.x.copy()
    ctrl._warm = warm
    one_shot = ctrl.solve(newer, sc)
    assert split.ok and one_shot.ok
    np.testing.assert_array_equal(c.x, x_split)


def test_speculation_is_kept_only_for_the_same_inputs(controllers):
    """speculate() answers the tick only when the tick's snapshot (and issued brake command) is
    the one it solved for, and then with exactly the step a solve at the tick would give."""
    ctrl = controllers["planar"]
    c = ctrl._c
    sc = scenario()
    first, older = state(x=70.0), state(x=70.0 + 24.8 * 0.035, y=0.05, r=0.01)
    newer = dataclasses.replace(older, x_m=older.x_m + 0.25, y_m=0.06)

    def fresh(snapshot_prep, snapshot_tick, issued=None):
        ctrl.reset()
        ctrl.solve(first, sc)
        if issued is not None:
            ctrl.note_issued(issued)
        ctrl.prepare(snapshot_prep, sc)
        return ctrl.finish(ctrl.solve_c(snapshot_tick, sc)), c.x.copy()

    _, x_same = fresh(older, older)
    _, x_newer = fresh(older, newer)
    for tick_snapshot, expected in ((older, x_same), (newer, x_newer)):
        ctrl.reset()
        ctrl.solve(first, sc)
        ctrl.prepare(older, sc)
        ctrl.speculate(older, sc)
        hits = ctrl.speculation_hits
        res = ctrl.finish(ctrl.solve_c(tick_snapshot, sc))
        assert res.ok
        assert ctrl.speculation_hits == hits + (tick_snapshot is older)
        np.testing.assert_array_equal(c.x, expected)
    # a different issued brake command changes x_0: the speculation is not used
    ctrl.reset()
    ctrl.solve(first, sc)
    ctrl.prepare(older, sc)
    ctrl.speculate(older, sc)
    hits = ctrl.speculation_hits
    ctrl.note_issued(np.array([500.0, 500.0, 0.0, 0.0]))
    ctrl.finish(ctrl.solve_c(older, sc))
    assert ctrl.speculation_hits == hits
