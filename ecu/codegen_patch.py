"""Edits to the C that CasADi 3.8.2 generates for the HPIPM QP (conic) of ecu.ocp.rti_functions.

Each patch finds an exact anchor line and raises PatchError when it is missing, so a
CasADi upgrade that changes the generated code stops the build instead of silently
shipping an unpatched solver (tests/ecu/test_codegen_patch.py checks this).

1. REQUIRED (docs/models.md §5): the generated HPIPM call fills `struct
   d_ocp_qp_ipm_arg` field by field and never initialises dual_gap_max, lam0_min,
   t0_min, t0_init and update_fact_exit, which stay stack garbage; HPIPM then never meets
   its exit test (every QP to iter_max, status 1). Fix: call
   d_ocp_qp_ipm_arg_set_default(mode, &p.hpipm_options) before the first assignment;
   the generated assignments that follow still override the defaults.
2. Statistics: record the HPIPM status and IPM iteration count of the last QP in
   file-scope variables, read by the exported hil_qp_stats(); the generated QP function
   otherwise only returns -1 for any non-zero status.
(3., 4. were the SQP iteration cap and the "nf" skip of sqpmethod's final re-linearisation;
   the SQP loop is now the runtime's, one prep + one qp per iteration, ecu.ocp.rti_functions.)
5. Persistent HPIPM memory: casadi_hpipm_solve mallocs its five HPIPM blocks (dims, QP,
   solution, IPM arguments, IPM workspace; ~0.3 MB), creates (zero-fills) the HPIPM
   structures in them and frees them again on every QP. Above glibc's mmap threshold
   that is an mmap/munmap pair and a page fault on every page the IPM touches, each
   solve (15 % of a planar solve was kernel time in perf, 4 % more hpipm_zero_memset).
   The blocks are now file-scope buffers that grow once and are kept, and the structures
   (file-scope too) are created once: their sizes depend only on the fixed dimensions,
   d_ocp_qp_set_all rewrites all QP data each call, the IPM arguments are still copied
   in each call, and with warm_start 0 the IPM initialises its iterates itself (acados
   reuses HPIPM workspaces the same way). One memory slot per library
   (CASADI_MAX_NUM_THREADS 1; a second controller in one process loads a private copy
   of the .so), so file-scope state is safe. Results are bit-identical.
6. Gathers instead of sparse projections: casadi_hpipm_solve copies the QP data into
   HPIPM's blocks with casadi_project (and casadi_hpipm_mproject, the same and a scale),
   which walks the whole source matrix once per target block (five times the constraint
   Jacobian), through a dense scatter vector: 9 % of all solver samples in perf. The
   sparsities are fixed per library, so each call site gets, on its first call, the map
   from each target nonzero to its source nonzero (found by projecting the source's
   indices through the same casadi_project), and from then on is one gather, the same
   copies and the same multiplications: bit-identical.
7. Only the real boxes: CasADi's HPIPM interface boxes every variable of every stage
   (nbx = nx, nbu = nu), an unbounded one with -1e8 <= z <= 1e8, so HPIPM carried 2 x 21
   one-sided box rows per stage of which 12 are real (planar). The boxes are now the
   variables with a finite bound (ecu.codegen.real_boxes: x_0 pinned in full, the
   bounded states and the controls from stage 1 on): the dims and box indices are the
   generated tables hil_nbx/hil_idxbx (and _bu), the dense bounds are compacted onto
   the boxed entries before HPIPM reads them, and the box multipliers scattered back
   (zero on the unboxed variables). The QP is the same, the IPM's path is not (its mu
   averages over fewer rows): the step equals the all-boxes one to the IPM's tolerance,
   not bit for bit (tests/ecu/test_rti.py states the bound).
8. A tolerance for the tests: the exported hil_qp_set_tol(tol, iter_max) overrides the
   configured HPIPM tolerances (all four residuals) and iteration cap of the following
   QPs, tol <= 0 restores them. Solved tightly, the real-box QP and sqpmethod's all-box
   QP give one step, which tests/ecu/test_rti.py compares to 1e-6; at the working
   tolerance the two IPM paths stop at different points.
"""

from __future__ import annotations

import re

PATCH_VERSION = "hil-5"

_MU0 = re.compile(r"^(?P<ind>[ \t]*)p\.hpipm_options\.mu0 = [^;]*;[ \t]*$", re.M)
_MODE = re.compile(r"^[ \t]*p\.hpipm_options\.mode = (?P<mode>\d+);[ \t]*$", re.M)
_HPIPM_SOLVE = "  casadi_hpipm_solve(&d, arg, res, iw, w);\n"
_HPIPM_FN = ("int casadi_hpipm_solve(struct casadi_hpipm_data* d, const double** arg, double** res, "
             "casadi_int* iw, double* w) {\n")
_HPIPM_MALLOC = re.compile(r"^(?P<ind>[ \t]*)void \*(?P<name>\w+_mem) = malloc\((?P<size>\w+_size)\);[ \t]*$", re.M)
_HPIPM_FREE = re.compile(r"^[ \t]*free\((?P<name>\w+_mem)\);[ \t]*\n", re.M)
_HPIPM_STRUCT = re.compile(r"^(?P<ind>[ \t]*)struct (?P<name>d_ocp_qp\w*) (?P<var>\w+);[ \t]*$", re.M)
_HPIPM_CREATES = ("d_ocp_qp_dim_create", "d_ocp_qp_dim_set_all", "d_ocp_qp_create", "d_ocp_qp_sol_create",
                  "d_ocp_qp_ipm_arg_create", "d_ocp_qp_ipm_ws_create")
_HPIPM_CREATE = re.compile(r"^(?P<ind>[ \t]*)(?P<call>(?P<name>" + "|".join(_HPIPM_CREATES) + r")\([^;]*\);)", re.M)
_HPIPM_BLOCKS = ("dim_mem", "qp_mem", "qp_sol_mem", "ipm_arg_mem", "ipm_mem")
_HPIPM_TYPES = ("d_ocp_qp_dim", "d_ocp_qp", "d_ocp_qp_sol", "d_ocp_qp_ipm_arg", "d_ocp_qp_ipm_ws")
_PROJECT_CALL = re.compile(r"^(?P<ind>[ \t]*)(?P<fn>casadi_project|casadi_hpipm_mproject)\((?P<args>[^;]*)\);[ \t]*$", re.M)
ARG_DEFAULT_CALL = "d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) {mode}, &p.hpipm_options);"


class PatchError(RuntimeError):
    """The generated C no longer has the shape a patch expects (CasADi changed?)."""


def _one(pattern_or_str, src: str, what: str):
    if isinstance(pattern_or_str, str):
        n = src.count(pattern_or_str)
        if n != 1:
            raise PatchError(f"{what}: expected exactly one anchor {pattern_or_str!r}, found {n}")
        return src.index(pattern_or_str)
    found = list(pattern_or_str.finditer(src))
    if len(found) != 1:
        raise PatchError(f"{what}: expected exactly one match of /{pattern_or_str.pattern}/, found {len(found)}")
    return found[0]


def patch_hpipm_arg_defaults(src: str) -> str:
    """Insert the HPIPM argument default call before `p.hpipm_options.mu0 = ...;` (required)."""
    mu0 = _MU0.search(src)
    if mu0 is None:
        raise PatchError("HPIPM fix: anchor line 'p.hpipm_options.mu0 = ...;' not found in the generated C")
    mode = _MODE.search(src, mu0.end())
    if mode is None:
        raise PatchError("HPIPM fix: 'p.hpipm_options.mode = <int>;' not found after the mu0 line")
    if "d_ocp_qp_ipm_arg_set_default((enum hpipm_mode)" in src:
        return src  # already patched
    call = mu0.group("ind") + ARG_DEFAULT_CALL.format(mode=mode.group("mode")) + "\n"
    return src[: mu0.start()] + call + src[mu0.start():]


def patch_qp_stats(src: str) -> str:
    """Patch 2: keep the HPIPM status and IPM iteration count of the last QP (the generated QP
    function only returns -1 on any non-zero status) for the exported hil_qp_stats()."""
    i = _one(_HPIPM_SOLVE, src, "QP status hook")
    hook = "  hil_qp_status = d.return_status; hil_qp_iter = d.iter_count;\n"
    src = src[: i + len(_HPIPM_SOLVE)] + hook + src[i + len(_HPIPM_SOLVE):]
    head = ("/* hil: QP statistics (ecu/codegen_patch.py, patch 2) */\n"
            "static int hil_qp_status = 0;\nstatic long long hil_qp_iter = 0;\n")
    tail = ("\n/* hil: exported accessor */\n"
            "void hil_qp_stats(long long* out) { out[0] = hil_qp_status; out[1] = hil_qp_iter; }\n")
    return head + src + tail


def patch_hpipm_persistent_memory(src: str) -> str:
    """casadi_hpipm_solve: keep HPIPM's five memory blocks and structures between calls (patch 5)."""
    start = _one(_HPIPM_FN, src, "HPIPM memory")
    end = src.find("\n}\n", start)
    if end < 0:
        raise PatchError("HPIPM memory: end of casadi_hpipm_solve not found")
    body = src[start:end]
    found = {k: [m.group("name") for m in rx.finditer(body)] for k, rx in
             (("malloc", _HPIPM_MALLOC), ("free", _HPIPM_FREE), ("struct", _HPIPM_STRUCT),
              ("create", _HPIPM_CREATE))}
    want = {"malloc": _HPIPM_BLOCKS, "free": _HPIPM_BLOCKS, "struct": _HPIPM_TYPES, "create": _HPIPM_CREATES}
    for k in want:
        if sorted(found[k]) != sorted(want[k]):
            raise PatchError(f"HPIPM memory: expected one {k} each of {want[k]} in casadi_hpipm_solve, "
                             f"found {found[k]}")
    body = _HPIPM_MALLOC.sub(lambda m: f"{m.group('ind')}void *{m.group('name')} = hil_hpipm_buf("
                             f"{_HPIPM_BLOCKS.index(m.group('name'))}, {m.group('size')});", body)
    body = _HPIPM_FREE.sub("", body)
    body = _HPIPM_STRUCT.sub(lambda m: f"{m.group('ind')}static struct {m.group('name')} {m.group('var')};", body)

    def create_once(m):
        last = m.group("name") == "d_ocp_qp_ipm_ws_create"      # the last one: all created
        return (f"{m.group('ind')}if (!hil_hpipm_ready) {m.group('call')}"
                + (f"\n{m.group('ind')}hil_hpipm_ready = 1;" if last else ""))
    body = _HPIPM_CREATE.sub(create_once, body)
    n = len(_HPIPM_BLOCKS)
    helper = ("/* hil: persistent HPIPM memory and structures (ecu/codegen_patch.py, patch 5) */\n"
              "static int hil_hpipm_ready = 0;\n"
              "static void* hil_hpipm_buf(int slot, int size) {\n"
              f"  static void* buf[{n}];\n  static int cap[{n}];\n"
              "  if (size > cap[slot]) {\n    free(buf[slot]);\n    buf[slot] = malloc(size);\n"
              "    cap[slot] = buf[slot] ? size : 0;\n    hil_hpipm_ready = 0;  /* new memory: create again */\n"
              "  }\n  return buf[slot];\n}\n")
    return src[:start] + helper + body + src[end:]


_GATHER_HELPER = """/* hil: gathers for the QP data conversion (ecu/codegen_patch.py, patch 6) */
static casadi_int* hil_gather_map[{n}];
static int hil_gather(int slot, casadi_real factor, int scale, const casadi_real* x, const casadi_int* sp_x,
                      casadi_real* y, const casadi_int* sp_y, casadi_real* w) {{
  casadi_int i, n = sp_y[2 + sp_y[1]];
  casadi_int* m = hil_gather_map[slot];
  if (!m) {{
    casadi_int nx = sp_x[2 + sp_x[1]];
    casadi_real* ix = (casadi_real*) malloc((nx ? nx : 1) * sizeof(casadi_real));
    casadi_real* iy = (casadi_real*) malloc((n ? n : 1) * sizeof(casadi_real));
    m = (casadi_int*) malloc((n ? n : 1) * sizeof(casadi_int));
    if (!ix || !iy || !m) {{ free(ix); free(iy); free(m); return 1; }}
    for (i = 0; i < nx; ++i) ix[i] = (casadi_real) (i + 1);
    casadi_project(ix, sp_x, iy, sp_y, w);   /* the source index of each target nonzero, 0: none */
    for (i = 0; i < n; ++i) m[i] = (casadi_int) iy[i] - 1;
    free(ix);
    free(iy);
    hil_gather_map[slot] = m;
  }}
  for (i = 0; i < n; ++i) y[i] = m[i] >= 0 ? x[m[i]] : 0;
  if (scale) for (i = 0; i < n; ++i) y[i] *= factor;
  return 0;
}}
"""


def patch_gathers(src: str) -> str:
    """casadi_hpipm_solve: each casadi_project / casadi_hpipm_mproject call a gather (patch 6)."""
    start = _one(_HPIPM_FN, src, "QP gathers")
    end = src.find("\n}\n", start)
    body = src[start:end]
    calls = list(_PROJECT_CALL.finditer(body))
    if not calls:
        raise PatchError("QP gathers: no casadi_project / casadi_hpipm_mproject call in casadi_hpipm_solve")
    out, last = [], 0
    for slot, m in enumerate(calls):
        args = [a.strip() for a in m.group("args").split(",")]
        if m.group("fn") == "casadi_project" and len(args) == 5:
            factor, scale, rest = "1.0", 0, args
        elif m.group("fn") == "casadi_hpipm_mproject" and len(args) == 6:
            factor, scale, rest = args[0], 1, args[1:]
        else:
            raise PatchError(f"QP gathers: unexpected call {m.group(0).strip()!r}")
        out.append(body[last:m.start()])
        out.append(f"{m.group('ind')}if (hil_gather({slot}, {factor}, {scale}, {', '.join(rest)})) return 1;")
        last = m.end()
    body = "".join(out) + body[last:]
    return src[:start] + _GATHER_HELPER.format(n=len(calls)) + body + src[end:]


_NB_ASSIGN = ("  p.nbx = nx;\n", "  p.nbu = nu;\n")
_IDXB_SET = ("d->hidxbx[k][i] = i;", "d->hidxbu[k][i] = i;")
_QP_SET_ALL = "    d_ocp_qp_set_all(d->hA, d->hB, d->hb,\n"
_LAM_X = ("      for (k=0;k<p->nbx[i];++k) {\n        d_qp->lam_x[offset+k] = (lam_ub[k+p->nbu[i]]-lam_lb[k+p->nbu[i]])*2;\n"
          "      }\n      offset += p->nbx[i];\n      for (k=0;k<p->nbu[i];++k) {\n"
          "        d_qp->lam_x[offset+k] = (lam_ub[k]-lam_lb[k])*2;\n      }\n      offset += p->nbu[i];\n")
_LAM_X_NEW = ("      for (k=0;k<p->nx[i];++k) d_qp->lam_x[offset+k] = 0;\n"
              "      for (k=0;k<p->nbx[i];++k) {\n        d_qp->lam_x[offset+d->hidxbx[i][k]] = (lam_ub[k+p->nbu[i]]-lam_lb[k+p->nbu[i]])*2;\n"
              "      }\n      offset += p->nx[i];\n      for (k=0;k<p->nu[i];++k) d_qp->lam_x[offset+k] = 0;\n"
              "      for (k=0;k<p->nbu[i];++k) {\n        d_qp->lam_x[offset+d->hidxbu[i][k]] = (lam_ub[k]-lam_lb[k])*2;\n"
              "      }\n      offset += p->nu[i];\n")
_COMPACT = """    /* hil: the dense bounds onto the real boxes (patch 7); idxb rises, so in place is safe */
    for (k=0;k<p->N+1;++k) {
      for (i=0;i<p->nbx[k];++i) { d->hlbx[k][i] = d->hlbx[k][d->hidxbx[k][i]]; d->hubx[k][i] = d->hubx[k][d->hidxbx[k][i]]; }
      for (i=0;i<p->nbu[k];++i) { d->hlbu[k][i] = d->hlbu[k][d->hidxbu[k][i]]; d->hubu[k][i] = d->hubu[k][d->hidxbu[k][i]]; }
    }
"""


def _c_ints(values) -> str:
    return "{" + ", ".join(str(int(v)) for v in values) + "}" if len(values) else "{0}"


def patch_real_boxes(src: str, idxbx: list, idxbu: list) -> str:
    """Patch 7: HPIPM boxes only the variables listed per stage (idxbx[k], idxbu[k], rising)."""
    for lst in (idxbx, idxbu):
        if any(list(ix) != sorted(set(ix)) for ix in lst):
            raise ValueError("real boxes: each stage's box indices must rise strictly")
    start = _one(_HPIPM_FN, src, "real boxes")
    end = src.find("\n}\n", start)
    body = src[start:end]
    for anchor in (_QP_SET_ALL, _LAM_X):
        _one(anchor, body, "real boxes")
    body = body.replace(_QP_SET_ALL, _COMPACT + _QP_SET_ALL).replace(_LAM_X, _LAM_X_NEW)
    src = src[:start] + body + src[end:]
    for old, name in zip(_NB_ASSIGN, ("hil_nbx", "hil_nbu")):
        _one(old, src, "real boxes")
        src = src.replace(old, old.replace("nx;", name + ";").replace("nu;", name + ";"))
    for old, name in zip(_IDXB_SET, ("hil_idxbx", "hil_idxbu")):
        _one(old, src, "real boxes")
        src = src.replace(old, old.replace("= i;", f"= {name}[offset+i];"))
    tables = ("/* hil: the real boxes of each stage (ecu/codegen_patch.py, patch 7) */\n"
              f"static const int hil_nbx[] = {_c_ints([len(ix) for ix in idxbx])};\n"
              f"static const int hil_nbu[] = {_c_ints([len(ix) for ix in idxbu])};\n"
              f"static const int hil_idxbx[] = {_c_ints([i for ix in idxbx for i in ix])};\n"
              f"static const int hil_idxbu[] = {_c_ints([i for ix in idxbu for i in ix])};\n")
    setup = src.index("void casadi_hpipm_set_work(")
    return src[:setup] + tables + src[setup:]


_INF_ASSIGN = re.compile(r"^  p\.inf = [^;]*;[ \t]*$", re.M)
_TOL_OVERRIDE = """  if (hil_tol > 0) {  /* hil: hil_qp_set_tol (ecu/codegen_patch.py, patch 8) */
    p.hpipm_options.res_g_max = p.hpipm_options.res_b_max = hil_tol;
    p.hpipm_options.res_d_max = p.hpipm_options.res_m_max = hil_tol;
    p.hpipm_options.iter_max = hil_iter_max;
  }
"""


def patch_tolerance_override(src: str) -> str:
    """Patch 8: hil_qp_set_tol(tol, iter_max) overrides the QP's tolerances (tests only)."""
    m = _one(_INF_ASSIGN, src, "tolerance override")
    head = ("/* hil: a tolerance override for the tests (ecu/codegen_patch.py, patch 8) */\n"
            "static double hil_tol = 0;\nstatic int hil_iter_max = 0;\n")
    tail = ("\nvoid hil_qp_set_tol(double tol, int iter_max) { hil_tol = tol; hil_iter_max = iter_max; }\n")
    return head + src[:m.start()] + _TOL_OVERRIDE + src[m.start():] + tail


def apply_all(src: str, boxes: tuple | None = None) -> str:
    """All patches; `boxes` = (idxbx, idxbu) per stage for patch 7 (None: CasADi's all-boxes QP)."""
    src = patch_hpipm_persistent_memory(patch_hpipm_arg_defaults(src))
    if boxes is not None:
        src = patch_real_boxes(src, *boxes)
    return patch_tolerance_override(patch_qp_stats(patch_gathers(src)))
