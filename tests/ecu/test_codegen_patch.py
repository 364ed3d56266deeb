"""The REQUIRED HPIPM fix (perf-probe step 7) must apply to what CasADi generates today,
and the generator must refuse to build when it cannot apply it (e.g. after a CasADi
upgrade that renames the anchor line)."""

import re

import pytest

from ecu import codegen
from ecu.codegen_patch import PatchError, apply_all, patch_hpipm_arg_defaults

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
    assert "hil_solver_stats" in src and "hil nf patch" in src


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
