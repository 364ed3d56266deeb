"""--against acados runs acados in the bench's process: its HPIPM/BLASFEO (same sonames as the
project's, another build) must be separate copies, in a linker namespace of their own."""

from pathlib import Path

import numpy as np
import pytest

from ecu import blasfeo, codegen
from tools import acados_native, solver_bench


def _mapped(name: str) -> dict:
    """Executable mappings of libraries whose file name is `name`: path -> number of copies."""
    seen = {}
    for line in Path("/proc/self/maps").read_text().splitlines():
        f = line.split()
        if len(f) >= 6 and "x" in f[1] and Path(f[-1]).name == name:
            seen[f[-1]] = seen.get(f[-1], 0) + 1
    return seen


def test_a_library_opened_in_a_new_namespace_gets_its_own_hpipm(controllers):
    """The project's own solver (already loaded, base namespace) opened again in a new
    namespace: a second, separate libhpipm.so is mapped, not the loaded one reused."""
    lib = codegen.library_path("planar")
    before = sum(_mapped("libhpipm.so").values())
    assert before >= 1
    handle, lmid = acados_native.open_namespace(lib, lib)
    assert handle and lmid > 0
    assert sum(_mapped("libhpipm.so").values()) == before + 1


def _acados_built() -> bool:
    root = codegen.cache_root()
    return (root / f"acados-planar-{codegen.cache_key('planar')}" / ".built").exists() and \
        (root / f"acados-env-{blasfeo.VERSION}" / ".ready").exists()


@pytest.mark.skipif(not _acados_built(), reason="no cached acados build of this planar OCP (hil solver-bench --against acados makes it)")
def test_acados_in_process_solves_the_recorded_steps_next_to_ours(controllers):
    from tools.acados_bench import AcadosRival
    ctrl, steps = solver_bench.record("planar", "nominal", controller=controllers["planar"], progress=False)
    steps = steps[:40]
    rival = AcadosRival(ctrl, steps, progress=False)
    r = solver_bench.replay(ctrl, steps, 0.0, other=rival.solve)
    assert r["max_solution_diff"] < 1e-9
    out = {"warm_solve_ms_p50": 1.0, "warm_solve_ms_p99": 1.0}
    t = rival.take(out, "warm")
    assert len(t["solve"]) == len(steps) and np.all(t["qp"] > 0) and out["acados_failed_solves"] == 0
    assert out["ratio_warm_p50"] > 0
    assert out["acados_max_steer_diff_rad"] < 1e-3       # both IPMs at tolerance 1e-4 (the L1 brake term: see tools/acados_bench.py)
    assert 1 <= out["acados_qp_iterations_p50"] <= 10
    libs = _mapped("libhpipm.so")
    assert any("acados" in p for p in libs) and any("acados" not in p for p in libs)
