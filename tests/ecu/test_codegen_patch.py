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
