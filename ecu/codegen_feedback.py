"""The feedback on the preparation's own snapshot as one exported C call (ecu/csolver.py
SolverLibrary.run_feedback_x0): `online_x0`, the x_0 bounds of the step and `qp`; and the
preparation as one (SolverLibrary.run_prep: `prep` with its arg and res arrays restored in C).

From Python the same work is three foreign calls and two numpy operations (CFunction.__call__
restores each function's arg and res arrays first). 35 ms after the last solve that glue is cold
too: the feedback took 0.07-0.08 ms more than the QP's own clock measured inside it (hil
solver-bench, quiet). In C it is the three steps and nothing else. The x_0 bounds are computed as
numpy did them (x_0 - w0 in double, both sides equal): the same step, bit for bit. The QP's
status and iteration count come back in the same call (no hil_qp_stats call after it).
"""

from __future__ import annotations

from ecu.codegen_patch import PatchError

ONLINE_FAILED = 1000        # hil_feedback_x0's return code when online_x0 failed (qp returns 0 or -1)

FEEDBACK_C = f"""
/* hil: the feedback on the preparation's own snapshot in one call (ecu/codegen_feedback.py) */
struct hil_call {{          /* a generated function bound to its buffers (ecu/csolver.py CFunction.call_struct) */
  void** arg; void** res; const void* arg0; const void* res0;
  long long arg_bytes, res_bytes; casadi_int* iw; casadi_real* w; long long mem;
}};
#define HIL_CALL(fn, c) (memcpy((c)->arg, (c)->arg0, (size_t) (c)->arg_bytes), \\
  memcpy((c)->res, (c)->res0, (size_t) (c)->res_bytes), \\
  fn((const casadi_real**) (c)->arg, (casadi_real**) (c)->res, (c)->iw, (c)->w, (int) (c)->mem))
CASADI_SYMBOL_EXPORT int hil_prep(const struct hil_call* prep_call) {{   /* the preparation, restore included */
  return HIL_CALL(prep, prep_call);
}}
CASADI_SYMBOL_EXPORT int hil_feedback_x0(const struct hil_call* x0_call, const struct hil_call* qp_call,
                                         const casadi_real* x0, const casadi_real* w0,
                                         casadi_real* dlbx, casadi_real* dubx, long long nx, long long* stats) {{
  long long i;
  int rc;
  if (HIL_CALL(online_x0, x0_call)) return {ONLINE_FAILED};
  for (i = 0; i < nx; ++i) dlbx[i] = dubx[i] = x0[i] - w0[i];
  rc = HIL_CALL(qp, qp_call);
  stats[0] = hil_qp_status; stats[1] = hil_qp_iter;      /* as hil_qp_stats gives them (patch 2) */
  return rc;
}}
"""


def add_feedback_call(src: str) -> str:
    """The generated C with hil_prep and hil_feedback_x0 at its end (after prep, online_x0 and qp)."""
    for fn in ("prep", "online_x0", "qp"):
        if f"CASADI_SYMBOL_EXPORT int {fn}(const casadi_real** arg, casadi_real** res" not in src:
            raise PatchError(f"feedback call: the generated function {fn} is missing")
    return src + FEEDBACK_C
