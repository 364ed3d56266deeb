"""The REQUIRED HPIPM fix (docs/models.md §5) must apply to what CasADi generates today,
and the generator must refuse to build when it cannot apply it (e.g. after a CasADi
upgrade that renames the anchor line)."""

import re

import pytest

from ecu import codegen
from ecu.codegen_patch import PatchError, apply_all, patch_hpipm_arg_defaults, patch_hpipm_persistent_memory

FIX = re.compile(r"d_ocp_qp_ipm_arg_set_default\(\(enum hpipm_mode\) (\d+), &p\.hpipm_options\);\n"
                 r"\s*p\.hpipm_options\.mu0 = ")


def test_fix_applies_to_freshly_generated_c(tmp_path):
    pytest.importorskip("casadi")
    c_file = codegen.generate_c("lin-bicycle", tmp_path)
    src = c_file.read_text()
    m = FIX.search(src)
    assert m, "the HPIPM argument default call is not right before the first mu0 assignment"
    assert m.group(1) == "0"  # speed_abs, as configured (enum hpipm_mode SPEED_ABS = 0)
    assert src.count("d_ocp_qp_ipm_arg_set_default(") == 1
    assert "hil_qp_stats" in src and src.count("hil_qp_status = d.return_status;") == 1


def test_cached_planar_build_is_patched(controllers):
    src = (controllers["planar"].so_path.parent / "solver.c").read_text()
    assert FIX.search(src)


def test_missing_anchor_raises():
    with pytest.raises(PatchError, match="mu0"):
        patch_hpipm_arg_defaults("int f(void) {\n  p.hpipm_options.mu_zero = 10.;\n}\n")


def test_missing_mode_raises():
    with pytest.raises(PatchError, match="mode"):
        patch_hpipm_arg_defaults("  p.hpipm_options.mu0 = 10.;\n")


def test_other_anchors_raise():
    with pytest.raises(PatchError):
        apply_all("  p.hpipm_options.mu0 = 10.;\n  p.hpipm_options.mode = 0;\n")


def test_patch_is_idempotent():
    src = "  p.hpipm_options.mu0 = 10.;\n  p.hpipm_options.mode = 2;\n"
    once = patch_hpipm_arg_defaults(src)
    assert "(enum hpipm_mode) 2" in once
    assert patch_hpipm_arg_defaults(once) == once


def _hpipm_solve_body(src: str) -> str:
    start = src.index("int casadi_hpipm_solve(")
    return src[start: src.index("\n}\n", start)]


def test_hpipm_memory_is_persistent_in_freshly_generated_c(tmp_path):
    """Patch 5: no malloc/free of HPIPM memory per QP (mmap + page faults every solve)."""
    pytest.importorskip("casadi")
    src = codegen.generate_c("lin-bicycle", tmp_path).read_text()
    body = _hpipm_solve_body(src)
    assert "malloc(" not in body and "free(" not in body
    assert body.count("hil_hpipm_buf(") == 5
    assert src.count("static void* hil_hpipm_buf(int slot, int size)") == 1


def test_hpipm_memory_patch_refuses_unknown_shape():
    fn = ("int casadi_hpipm_solve(struct casadi_hpipm_data* d, const double** arg, double** res, "
          "casadi_int* iw, double* w) {\n")
    four = fn + "".join(f"    void *{m}_mem = malloc({m}_size);\n" for m in ("dim", "qp", "qp_sol", "ipm")) + \
        "".join(f"    free({m}_mem);\n" for m in ("dim", "qp", "qp_sol", "ipm")) + "}\n"
    with pytest.raises(PatchError, match="HPIPM memory"):
        patch_hpipm_persistent_memory(four)
    with pytest.raises(PatchError, match="HPIPM memory"):
        patch_hpipm_persistent_memory("int main(void) {\n  return 0;\n}\n")


def test_qp_data_conversion_is_gathers_in_freshly_generated_c(tmp_path):
    """Patch 6: no sparse projection is left in the QP data conversion (since patch 11 its own
    function, hil_qp_convert), each call site is a gather."""
    pytest.importorskip("casadi")
    src = codegen.generate_c("lin-bicycle", tmp_path).read_text()
    start = src.index("static int hil_qp_convert(")
    body = src[start:src.index("\n}\n", start)]
    assert "casadi_project(" not in body and "casadi_hpipm_mproject(" not in body
    assert body.count("if (hil_gather(") >= 10
    assert "casadi_project(" not in _hpipm_solve_body(src)
    assert "static int hil_gather(int slot" in src


def test_gather_patch_refuses_an_unknown_call():
    from ecu.codegen_patch import _HPIPM_FN, patch_gathers
    with pytest.raises(PatchError, match="unexpected call"):
        patch_gathers(_HPIPM_FN + "  casadi_project(a, b, c);\n}\n")
    with pytest.raises(PatchError, match="no casadi_project"):
        patch_gathers(_HPIPM_FN + "  x = 1;\n}\n")


def test_real_boxes_in_freshly_generated_c(tmp_path):
    """Patch 7: HPIPM boxes only the bounded variables (x_0 pinned in full); patch 8's override is there."""
    pytest.importorskip("casadi")
    from ecu import layout as L
    lay = L.layout("lin-bicycle")
    idxbx, idxbu = codegen.real_boxes(lay)
    assert idxbx[0] == list(range(lay.nx)) and idxbx[1] == [L.VX, L.DELTA] and idxbx[lay.N] == [L.VX, L.DELTA]
    assert idxbu[1] == [0, 1] and idxbu[lay.N] == []
    src = codegen.generate_c("lin-bicycle", tmp_path).read_text()
    n = lay.N
    assert f"static const int hil_nbx[] = {{{lay.nx}, " + ", ".join(["2"] * n) + "};" in src
    assert "p.nbx = hil_nbx;" in src and "p.nbu = hil_nbu;" in src and "p.nbx = nx;" not in src
    assert "d_qp->lam_x[offset+d->hidxbx[i][k]]" in src
    assert "void hil_qp_set_tol(double tol, int iter_max)" in src


def test_real_boxes_refuses_unordered_indices_and_missing_anchors():
    from ecu.codegen_patch import patch_real_boxes, patch_tolerance_override
    with pytest.raises(ValueError, match="rise"):
        patch_real_boxes("", [[0, 2, 1]], [[]])
    with pytest.raises(PatchError, match="real boxes"):
        patch_real_boxes("int main(void) {\n}\n", [[0]], [[]])
    with pytest.raises(PatchError, match="tolerance override"):
        patch_tolerance_override("  p.infinity = 1;\n")


def test_qp_setup_runs_once_in_freshly_generated_c(tmp_path):
    """Patch 9: the qp function's structures are file-scope and set up under a guard, the HPIPM
    options (and patch 8's override) outside it, the per-stage pointer tables out of res."""
    pytest.importorskip("casadi")
    src = codegen.generate_c("lin-bicycle", tmp_path).read_text()
    start = src.index("/* hil: set up once per work vector")
    body = src[start:src.index("\n}\n", start)]
    assert "  static struct casadi_hpipm_data d;\n" in body and "  static struct casadi_qp_prob p_qp;\n" in body
    first, second = body.index("  if (hil_qp_setup) {\n"), body.rindex("  if (hil_qp_setup) {\n")
    options = body.index("d_ocp_qp_ipm_arg_set_default(")
    assert first < body.index("  casadi_qp_setup(&p_qp);") < options < body.index("if (hil_tol > 0)") < second
    assert body.index("  }\n", first) < options                        # the options are set on every call
    assert "casadi_hpipm_set_work(&d, &arg, &r, &iw1, &w1);" in body and "&res, &iw, &w);\n  casadi_hpipm_solve" not in body
    assert body.index("  d_qp.h = arg[0];") > body.index("hil_qp_setup_w = w;")   # the QP's data: per call
    assert re.search(r"static casadi_real\* hil_qp_ptrs\[(\d+)\];", body).group(1) == str(30 * (30 + 1))


def test_qp_setup_patch_refuses_an_unknown_shape():
    from ecu.codegen_patch import patch_qp_setup_once
    with pytest.raises(PatchError, match="QP set-up once"):
        patch_qp_setup_once("static int casadi_f5(void) {\n  return 0;\n}\n")


def test_two_work_vectors_on_one_qp_function_give_the_same_steps(controllers):
    """Patch 9 keeps one set-up per library and redoes it when another work vector comes: two
    bindings of the qp function (two work vectors), alternated, each give the step the other
    gives, bit for bit, and the first binding's work vector wiped between calls changes nothing
    for the second."""
    import numpy as np
    from ecu_cases import scenario, state

    from ecu.csolver import CFunction
    ctrl = controllers["planar"]
    c = ctrl._c
    ctrl.reset()
    ctrl.prepare(state(), scenario())
    dw2, cost2, lam_a2, lam_x2 = (np.zeros_like(b) for b in (c.dw, c.cost, c.lam_a, c.lam_x))
    other = CFunction(c.lib, "qp", [c.h, c.grad, c.a, c.lba, c.uba, c.dlbx, c.dubx, *c._qp_zeros, None, None],
                      [dw2, cost2, lam_a2, lam_x2])
    steps = []
    for fn, out in ((c.qp, c.dw), (other, dw2), (c.qp, c.dw), (other, dw2)):
        out[:] = np.nan
        if fn is other:
            c.qp._w[:] = np.nan
        assert fn() == 0
        steps.append(out.copy())
    assert np.isfinite(steps[0]).all() and np.max(np.abs(steps[0])) > 0
    for s in steps[1:]:
        np.testing.assert_array_equal(s, steps[0])


def test_qp_clock_in_freshly_generated_c(tmp_path):
    """Patch 10: three clock reads in casadi_hpipm_solve, around the IPM call, and the export."""
    pytest.importorskip("casadi")
    src = codegen.generate_c("lin-bicycle", tmp_path).read_text()
    body = _hpipm_solve_body(src)
    t1, ipm, t2 = (body.index(k) for k in ("hil_t1 = hil_clock_ms();", "d_ocp_qp_ipm_solve(", "hil_t2 = hil_clock_ms();"))
    assert body.index("double hil_t0 = hil_clock_ms()") < t1 < ipm < t2 < body.index("hil_qp_ms[2] = hil_clock_ms() - hil_t2;")
    assert "void hil_qp_phase_times(double* out)" in src


def test_qp_clock_patch_refuses_an_unknown_shape():
    from ecu.codegen_patch import _HPIPM_FN, patch_qp_clock
    with pytest.raises(PatchError, match="QP clock"):
        patch_qp_clock(_HPIPM_FN + "    casadi_int k, i, j, n_row, offset;\n  x = 1;\n}\n")


def test_direct_fill_in_freshly_generated_c(tmp_path):
    """Patch 11: casadi_hpipm_solve converts through hil_qp_in (the direct fill once checked), the
    original conversion is a function of its own, and the map is rebuilt with new HPIPM structures."""
    pytest.importorskip("casadi")
    src = codegen.generate_c("planar", tmp_path).read_text()
    body = _hpipm_solve_body(src)
    assert "hil_qp_in(d, &qp, qp_mem, qp_size)" in body and "d_ocp_qp_set_all(" not in body
    assert body.index("if (!hil_hpipm_ready) hil_direct_state = 0;") < body.index("hil_qp_in(")
    convert = src[src.index("static int hil_qp_convert("):]
    assert convert.index("d_ocp_qp_set_all(") < convert.index("\n}\n")
    keep = src[src.index("static int hil_qp_keep("):]
    keep = keep[:keep.index("\n}\n")]
    assert "d->I, p->Isp" in keep and "d->u, p->usp" in keep and "d->x, p->xsp" in keep and "set_all" not in keep
    assert "int hil_qp_direct_state(void)" in src and "void hil_qp_set_direct(int on)" in src


def test_direct_fill_patch_refuses_an_unknown_conversion(tmp_path):
    """A statement it does not know in the conversion, or a gather it has no formula for, stops the build."""
    pytest.importorskip("casadi")
    from ecu.codegen_direct import patch_direct_fill
    from ecu.codegen_patch import apply_up_to_10
    src = codegen.generate_c("lin-bicycle", tmp_path, patch=apply_up_to_10).read_text()
    assert "hil_qp_in(" not in src and "hil_qp_in(" in patch_direct_fill(src)
    extra = src.replace("    d->iter_count = -1;\n", "    d->iter_count = -1;\n    d->lbx[0] *= 2;\n")
    with pytest.raises(PatchError, match="unknown statements"):
        patch_direct_fill(extra)
    other = src.replace("d_qp->lba, p->sp_ba, d->lg,", "d_qp->uba, p->sp_ba, d->lg,")
    with pytest.raises(PatchError, match="unexpected gather"):
        patch_direct_fill(other)
    with pytest.raises(PatchError, match="set_all"):
        patch_direct_fill(src.replace("d_ocp_qp_set_all(", "d_ocp_qp_set_everything("))


def test_the_feedback_in_one_c_call_gives_the_step_of_its_three_parts(controllers):
    """hil_feedback_x0 (ecu/codegen_feedback.py) = online_x0, the x_0 bounds and qp called one by one,
    bit for bit, and it writes x_0 and both bounds as they do."""
    import numpy as np
    from ecu_cases import scenario, state
    ctrl = controllers["planar"]
    c, nx = ctrl._c, ctrl.layout.nx
    ctrl.reset()
    ctrl.prepare(state(), scenario())
    saved = {k: getattr(c, k).copy() for k in ("h", "grad", "a", "lba", "uba", "dlbx", "dubx", "w0")}
    c.meas[:] = 0.0
    ctrl._load_measurement(state(vy=0.3), scenario())
    c.x0[:] = np.nan
    c.dlbx[:nx] = c.dubx[:nx] = np.nan
    c._stats[0] = c._stats[1] = -1
    rc, status, iterations, dt = c.run_feedback_x0()
    assert rc == 0 and status == 0 and iterations >= 1 and dt > 0
    one_call = (c.dw.copy(), c.x0.copy(), c.dlbx.copy(), c.dubx.copy())
    for k, v in saved.items():
        if k not in ("dlbx", "dubx"):
            np.testing.assert_array_equal(getattr(c, k), v)     # the call changed none of the QP's other inputs
    c.dw[:] = np.nan
    assert c.online_x0() == 0
    c.pin_x0()
    assert c.qp() == 0
    c._stats[0] = c._stats[1] = -1
    c.lib.hil_qp_stats(c._stats)
    assert (c._stats[0], c._stats[1]) == (status, iterations)     # the one call's stats are the QP's
    for a, b in zip(one_call, (c.dw, c.x0, c.dlbx, c.dubx)):
        np.testing.assert_array_equal(a, b)
    assert np.all(one_call[2][:nx] == c.x0 - c.w0[:nx]) and np.isfinite(one_call[0]).all()
