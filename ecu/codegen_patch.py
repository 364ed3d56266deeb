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
   copies and the same multiplications: bit-identical. The map is kept as int pairs
   (target, source) of the entries with a source, then the list of those without one
   (written 0): half the bytes of a casadi_int per target and no branch per entry, which
   counts most 35 ms after the last solve, when the maps come from memory.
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
9. The QP function's set-up once: CasADi's generated qp function builds its problem and
   data structures on every call (casadi_qp_setup, the 18 block tables unpacked, the
   HPIPM sizes, and ~30 arrays of per-stage pointers carved out of the work vectors by
   casadi_hpipm_set_work). All of it depends only on the fixed sparsities and on the work
   vectors, which the caller keeps (ecu.csolver.CFunction), so the structures are now
   file-scope and set up on the first call, and again only when the work vector is
   another one. The per-stage pointer arrays move from the caller's res array (restored
   between calls) to a file-scope table. What still runs per call: the QP's input and
   output pointers, and the HPIPM options (so hil_qp_set_tol, patch 8, still takes
   effect at once). Bit-identical.
10. The QP's own clock: casadi_hpipm_solve reads CLOCK_MONOTONIC three times, so the
   exported hil_qp_phase_times() gives the last QP's data conversion in (the gathers, the
   box compaction and HPIPM's set_all packing), the IPM itself and the conversion out, in
   ms (hil solver-bench splits its qp phase with it). Three clock reads, ~0.1 us.
11. The QP data straight into HPIPM's blocks, in ecu/codegen_direct.py (its docstring): one pass
   from the inputs into HPIPM's memory, on a map found once by packing tags, checked byte for
   byte against the conversion above on the second QP. Bit-identical.
"""

from __future__ import annotations

import re

PATCH_VERSION = "hil-9"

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
static int* hil_gather_map[{n}];    /* (target, source) pairs, then the targets without a source */
static int hil_gather_copies[{n}], hil_gather_zeros[{n}];
static int hil_gather(int slot, casadi_real factor, int scale, const casadi_real* x, const casadi_int* sp_x,
                      casadi_real* y, const casadi_int* sp_y, casadi_real* w) {{
  casadi_int i, n = sp_y[2 + sp_y[1]];
  int k, *m = hil_gather_map[slot], *z;
  if (!m) {{
    casadi_int nx = sp_x[2 + sp_x[1]];
    int nc = 0, nz = 0;
    casadi_real* ix = (casadi_real*) malloc((nx ? nx : 1) * sizeof(casadi_real));
    casadi_real* iy = (casadi_real*) malloc((n ? n : 1) * sizeof(casadi_real));
    m = (int*) malloc(2 * (n ? n : 1) * sizeof(int));
    if (!ix || !iy || !m) {{ free(ix); free(iy); free(m); return 1; }}
    for (i = 0; i < nx; ++i) ix[i] = (casadi_real) (i + 1);
    casadi_project(ix, sp_x, iy, sp_y, w);   /* the source index of each target nonzero, 0: none */
    for (i = 0; i < n; ++i) if (iy[i] > 0) {{ m[2 * nc] = (int) i; m[2 * nc + 1] = (int) iy[i] - 1; ++nc; }}
    for (i = 0; i < n; ++i) if (iy[i] <= 0) m[2 * nc + nz++] = (int) i;
    free(ix);
    free(iy);
    hil_gather_map[slot] = m;
    hil_gather_copies[slot] = nc;
    hil_gather_zeros[slot] = nz;
  }}
  z = m + 2 * hil_gather_copies[slot];
  if (scale) for (k = 0; k < hil_gather_copies[slot]; ++k) y[m[2 * k]] = factor * x[m[2 * k + 1]];
  else for (k = 0; k < hil_gather_copies[slot]; ++k) y[m[2 * k]] = x[m[2 * k + 1]];
  for (k = 0; k < hil_gather_zeros[slot]; ++k) y[z[k]] = 0;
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


_QP_STRUCTS = ("  struct casadi_hpipm_data d;\n  struct casadi_hpipm_prob p;\n"
               "  struct casadi_qp_data d_qp;\n  struct casadi_qp_prob p_qp;\n")
_QP_SETUP_START = "  d_qp.prob = &p_qp;\n"
_QP_IO = re.compile(r"(?:^  d_qp\.(?:h|g|a|lbx|ubx|lba|uba|x0|lam_x0|lam_a0|f|x|lam_x|lam_a) = (?:arg|res)\[\d+\];\n)+", re.M)
_QP_N = re.compile(r"^  p\.N = (?P<N>\d+);\n", re.M)
_QP_OPTIONS_END = re.compile(r"^  p\.inf = [^;]*;\n", re.M)
_QP_SET_WORK = "  casadi_hpipm_set_work(&d, &arg, &res, &iw, &w);\n"
_QP_SOLVE_CALL = "  casadi_hpipm_solve(&d, arg, res, iw, w);\n"
_QP_SET_WORK_NOOP = "    casadi_int** iw, casadi_real** w) {\n  (void)d; (void)arg; (void)res; (void)iw; (void)w;\n}\n"
_SET_WORK_FN = "void casadi_hpipm_set_work(struct casadi_hpipm_data* d, const casadi_real*** arg, casadi_real*** res,"
_SET_WORK_CARVE = re.compile(r"\*res \+= p->N ?(?:\+ ?1)?;")


def patch_qp_setup_once(src: str) -> str:
    """Patch 9: the QP function's problem and data structures set up on its first call only."""
    s0 = _one(_QP_STRUCTS, src, "QP set-up once")
    end = src.find("\n}\n", s0)
    body = src[s0:end]
    io = _one(_QP_IO, body, "QP set-up once")
    n = _one(_QP_N, body, "QP set-up once")
    opt_end = _one(_QP_OPTIONS_END, body, "QP set-up once")
    for anchor in (_QP_SETUP_START, _QP_SET_WORK, _QP_SOLVE_CALL):
        _one(anchor, body, "QP set-up once")
    if not body.index(_QP_SETUP_START) < io.start() < n.start() < opt_end.start() < body.index(_QP_SET_WORK):
        raise PatchError("QP set-up once: the set-up, the options and set_work are not in the expected order")
    _one(_QP_SET_WORK_NOOP, src, "QP set-up once")   # it must not advance the pointers it is given (it runs once)
    carved = len(_SET_WORK_CARVE.findall(src[_one(_SET_WORK_FN, src, "QP set-up once"):]
                                         .split("\n}\n", 1)[0]))
    if not carved:
        raise PatchError("QP set-up once: casadi_hpipm_set_work carves no pointer arrays out of res")
    table = carved * (int(n.group("N")) + 1)        # each an array of N or N+1 pointers
    head = ("  /* hil: set up once per work vector (ecu/codegen_patch.py, patch 9) */\n"
            + _QP_STRUCTS.replace("  struct", "  static struct")
            + f"  static casadi_real* hil_qp_ptrs[{table}];\n  static casadi_real* hil_qp_setup_w = 0;\n"
            "  int hil_qp_setup = w != hil_qp_setup_w;\n  if (hil_qp_setup) {\n")
    body = body.replace(io.group(0), "")                        # the QP's data pointers: per call, below
    body = body.replace(_QP_STRUCTS, head, 1)
    body = _QP_N.sub(lambda m: m.group(0) + "  }\n", body, count=1)            # the options: every call
    body = _QP_OPTIONS_END.sub(lambda m: "  if (hil_qp_setup) {\n" + m.group(0), body, count=1)
    body = body.replace(_QP_SET_WORK,
                        "  { casadi_real** r = hil_qp_ptrs; casadi_int* iw1 = iw; casadi_real* w1 = w;\n"
                        "    casadi_hpipm_set_work(&d, &arg, &r, &iw1, &w1); }\n"
                        "  hil_qp_setup_w = w;\n  }\n" + io.group(0))
    return src[:s0] + body + src[end:]


_HPIPM_LOCALS = "    casadi_int k, i, j, n_row, offset;\n"
_IPM_CALL = "\t  d_ocp_qp_ipm_solve(&qp, &qp_sol, &myarg, &workspace);\n"
_QP_OUT_END = "    if (d_qp->f) d_qp->f[0] = f;\n"
_CLOCK = """/* hil: the QP's own clock (ecu/codegen_patch.py, patch 10) */
#include <time.h>
static double hil_qp_ms[3];      /* conversion in, IPM, conversion out of the last QP [ms] */
static double hil_clock_ms(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec * 1e3 + t.tv_nsec * 1e-6;
}
void hil_qp_phase_times(double* out) { out[0] = hil_qp_ms[0]; out[1] = hil_qp_ms[1]; out[2] = hil_qp_ms[2]; }
"""


def patch_qp_clock(src: str) -> str:
    """Patch 10: the last QP's conversion in, IPM and conversion out times, for hil_qp_phase_times()."""
    start = _one(_HPIPM_FN, src, "QP clock")
    end = src.find("\n}\n", start)
    body = src[start:end]
    for anchor in (_IPM_CALL, _QP_OUT_END):
        _one(anchor, body, "QP clock")
    head = _one(_HPIPM_LOCALS, body, "QP clock") + len(_HPIPM_LOCALS)
    body = (body[:head] + "    double hil_t0 = hil_clock_ms(), hil_t1, hil_t2;\n" + body[head:])
    body = body.replace(_IPM_CALL, "    hil_t1 = hil_clock_ms();\n" + _IPM_CALL + "    hil_t2 = hil_clock_ms();\n")
    body = body.replace(_QP_OUT_END, _QP_OUT_END + "    hil_qp_ms[0] = hil_t1 - hil_t0; hil_qp_ms[1] = hil_t2 - hil_t1;"
                        " hil_qp_ms[2] = hil_clock_ms() - hil_t2;\n")
    return src[:start] + _CLOCK + body + src[end:]


def apply_up_to_10(src: str, boxes: tuple | None = None) -> str:
    """Patches 1-10; `boxes` = (idxbx, idxbu) per stage for patch 7 (None: CasADi's all-boxes QP)."""
    src = patch_hpipm_persistent_memory(patch_hpipm_arg_defaults(src))
    if boxes is not None:
        src = patch_real_boxes(src, *boxes)
    return patch_qp_clock(patch_qp_setup_once(patch_tolerance_override(patch_qp_stats(patch_gathers(src)))))


def apply_all(src: str, boxes: tuple | None = None) -> str:
    """All patches (1-10 here, 11 in ecu/codegen_direct.py) and the feedback call
    (ecu/codegen_feedback.py); both modules import this one."""
    from ecu.codegen_direct import patch_direct_fill
    from ecu.codegen_feedback import add_feedback_call
    return add_feedback_call(patch_direct_fill(apply_up_to_10(src, boxes)))
