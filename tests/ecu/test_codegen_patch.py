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
    """Patch 6: no sparse projection is left in casadi_hpipm_solve, each call site is a gather."""
    pytest.importorskip("casadi")
    src = codegen.generate_c("lin-bicycle", tmp_path).read_text()
    start = src.index("int casadi_hpipm_solve(struct casadi_hpipm_data* d")
    body = src[start:src.index("\n}\n", start)]
    assert "casadi_project(" not in body and "casadi_hpipm_mproject(" not in body
    assert body.count("if (hil_gather(") >= 10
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
