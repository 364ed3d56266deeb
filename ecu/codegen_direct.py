"""Patch 11 of the generated HPIPM QP (ecu/codegen_patch.py has 1-10): the QP data straight into
HPIPM's blocks.

casadi_hpipm_solve converts the QP data in two passes: gathers into CasADi's dense per-stage
blocks (A, B, b, Q, S, R, q, r, C, D, lg, ug, the box bounds), a row scaling of the dynamics
(-1/I), clips to +-inf, the box compaction of patch 7, and then HPIPM's d_ocp_qp_set_all, which
packs the dense blocks into its panel-major matrices and vectors. Every dense block is written
whole, zeros and all, and read again. The structure is fixed per library, so each number HPIPM
keeps comes from one input entry by one of nine fixed formulas (HIL_ROWF ... below). This patch
finds out where, once, and then writes HPIPM's memory from the inputs in one pass.

How the map is found, without knowing BLASFEO's layout (panel size, padding):
1. The first QP runs the original conversion (it builds the gathers' maps, patch 6).
2. Each dense entry HPIPM reads is written a tag, 2^40 + 1 + its number, and d_ocp_qp_set_all
   packs them; a scan of the QP's memory finds every tag (negated where HPIPM stores -ub), so
   each entry's place or places (b, r and q are kept twice). The formula and the input entry
   of each come from the gathers' maps and from the dense transfer probed with indices. An
   entry found a wrong number of times, or with a wrong sign, refuses the map.
3. The original conversion then runs again, for the QP that is solved.
4. On the next QP, after one IPM has run on the memory: from the same memory, once the direct
   fill, once the original conversion; the two must leave HPIPM's memory equal byte for byte
   (this also proves that the IPM does not write into the QP). Only then is the direct fill
   used (state 2); otherwise the original conversion stays (state -1).
What the original also wrote and the direct fill does not (the zeros, box indices, HPIPM's m
vector) stays as the original left it. The gathers the solution's conversion back needs (I, and
the initial guess x and u) still run. Bit-identical by construction and by the check of 4;
hil_qp_set_direct(0) switches back to the original conversion, for A/B tests.
"""

from __future__ import annotations

import re

from ecu.codegen_patch import _HPIPM_FN, PatchError

_GATHER = re.compile(r"^[ \t]*if \(hil_gather\((?P<slot>\d+), (?P<factor>[-\d.]+), (?P<scale>[01]), (?P<src>[\w>-]+), "
                     r"[\w>-]+, (?P<dst>d->\w+), (?P<sp>[\w>-]+), d->pv\)\) return 1;\n", re.M)
_TRANSFER = re.compile(r"^[ \t]*casadi_hpipm_dense_transfer\(1\.0, (?P<src>d_qp->[lu]bx), (?P<spx>p->\w+), "
                       r"(?P<dst>d->\w+), (?P<spy>p->\w+), d->pv\);\n", re.M)
_SET_ALL = re.compile(r"^[ \t]*d_ocp_qp_set_all\([^;]*&qp\);\n", re.M)
_KEPT = ("    d->iter_count = -1;\n", "    casadi_fill(d->pi, casadi_sp_nnz(p->pisp), 0.0);\n",
         "    casadi_fill(d->lam, p->nx_total+p->ng_total, 0.0);\n")
_REPLACED = ("    casadi_fill(d->lbu, p->nu_total, 0.0);\n", "    casadi_fill(d->ubu, p->nu_total, 0.0);\n",
             "    casadi_fill(d->lbx, p->nx_total, 0.0);\n", "    casadi_fill(d->ubx, p->nx_total, 0.0);\n",
             """    for (k=0;k<p->N;++k) {
      n_row = p->nx[k+1];
      for (i=0;i<n_row;++i) {
        f = -1/d->hI[k][i];
        d->hb[k][i]*=f;
        for (j=0;j<p->nx[k];++j) d->hA[k][i+j*n_row]*=f;
        for (j=0;j<p->nu[k];++j) d->hB[k][i+j*n_row]*=f;
      }
    }
""",
             "    casadi_clip_min(d->lbx, p->nx_total, -p->inf, 0);\n", "    casadi_clip_min(d->lbu, p->nu_total, -p->inf, 0);\n",
             "    casadi_clip_min(d->lg,  p->ng_total, -p->inf, 0);\n", "    casadi_clip_max(d->ubx, p->nx_total, p->inf, 0);\n",
             "    casadi_clip_max(d->ubu, p->nu_total, p->inf, 0);\n", "    casadi_clip_max(d->ug,  p->ng_total, p->inf, 0);\n")
_COMPACT_HEAD = "    /* hil: the dense bounds onto the real boxes (patch 7)"
# each dense block HPIPM reads: (gather source, factor, scale) as the generated C has it, the formula
# its entries get (HIL_* in _C), for the row-scaled ones the stage pointers and the columns of its
# blocks (struct hil_gathered in _C), and how many places HPIPM keeps each entry in
_GATHERED = {"d->A": ("d_qp->a", "1.0", "0", "HIL_ROWF", "d->hA", 0, 1),
             "d->B": ("d_qp->a", "1.0", "0", "HIL_ROWF", "d->hB", 1, 1),
             "d->b": ("d_qp->lba", "-1.0", "1", "HIL_NEGROWF", "d->hb", 2, 2),
             "d->C": ("d_qp->a", "1.0", "0", "HIL_COPY", None, None, 1),
             "d->D": ("d_qp->a", "1.0", "0", "HIL_COPY", None, None, 1),
             "d->R": ("d_qp->h", "0.5", "1", "HIL_HALF_H", None, None, 1),
             "d->S": ("d_qp->h", "0.5", "1", "HIL_HALF_H", None, None, 1),
             "d->Q": ("d_qp->h", "0.5", "1", "HIL_HALF_H", None, None, 1),
             "d->r": ("d_qp->g", "0.5", "1", "HIL_HALF_G", None, None, 2),
             "d->q": ("d_qp->g", "0.5", "1", "HIL_HALF_G", None, None, 2),
             "d->lg": ("d_qp->lba", "1.0", "0", "HIL_LG", None, None, 1),
             "d->ug": ("d_qp->uba", "1.0", "0", "HIL_UG", None, None, 1)}
_KEPT_GATHERS = {"d->I": "d_qp->a", "d->u": "d_qp->x0", "d->x": "d_qp->x0"}   # the conversion back reads them
_UNREAD = {"d->b2"}                                                           # set_all does not read it
# the box bounds: (transfer source, formula, stage pointers, box counts, box indices)
_BOUNDS = {"d->lbx": ("d_qp->lbx", "HIL_LB", "d->hlbx", "p->nbx", "d->hidxbx"),
           "d->ubx": ("d_qp->ubx", "HIL_UB", "d->hubx", "p->nbx", "d->hidxbx"),
           "d->lbu": ("d_qp->lbx", "HIL_LB", "d->hlbu", "p->nbu", "d->hidxbu"),
           "d->ubu": ("d_qp->ubx", "HIL_UB", "d->hubu", "p->nbu", "d->hidxbu")}

_DECLS = """  casadi_int k, i, j, n_row, offset;
  casadi_real f;
  const struct casadi_hpipm_prob* p = d->prob;
  const struct casadi_qp_prob* p_qp = p->qp;
  struct casadi_qp_data* d_qp = d->qp;
  (void) k; (void) i; (void) j; (void) n_row; (void) offset; (void) f; (void) p_qp; (void) d_qp;
"""

_C = r"""/* hil: the QP data straight into HPIPM's blocks (ecu/codegen_direct.py, patch 11) */
/* the original conversion: CasADi's dense blocks, then HPIPM's set_all */
static int hil_qp_convert(struct casadi_hpipm_data* d, struct d_ocp_qp* qp) {
@DECLS@@BLOCK@  return 0;
}
/* what the direct fill leaves to the original: the blocks the conversion back reads */
static int hil_qp_keep(struct casadi_hpipm_data* d) {
@DECLS@@KEPT@  return 0;
}
/* the formulas: value = f(input entry); ROWF / NEGROWF times the row's -1/I */
enum { HIL_ROWF, HIL_NEGROWF, HIL_COPY, HIL_HALF_H, HIL_HALF_G, HIL_LG, HIL_UG, HIL_LB, HIL_UB, HIL_KINDS };
static const int hil_direct_stride[HIL_KINDS] = {3, 3, 2, 2, 2, 2, 2, 2, 2};   /* (place, input[, row]) */
static int* hil_direct_map[HIL_KINDS];      /* place: a double's index in the QP's memory */
static int hil_direct_n[HIL_KINDS];
static casadi_real* hil_direct_fI;          /* -1/I per dynamics row, per call */
static int hil_direct_nI;
static int hil_direct_state = 0;            /* 0: to map, 1: mapped, checked next call, 2: in use, -1: refused */
static int hil_direct_on = 1;
#define HIL_TAG0 1099511627776.0            /* 2^40: a tag is HIL_TAG0 + 1 + the entry's number */
static void hil_direct_fill(struct casadi_hpipm_data* d, void* mem) {
  const struct casadi_qp_data* d_qp = d->qp;
  const casadi_real inf = d->prob->inf;
  casadi_real* q = (casadi_real*) mem;
  const casadi_real* fI = hil_direct_fI;
  const int* m;
  int e, n;
  casadi_real v;
  for (e = 0; e < hil_direct_nI; ++e) hil_direct_fI[e] = -1/d->I[e];
#define HIL_EACH(kind) for (m = hil_direct_map[kind], n = hil_direct_n[kind], e = 0; e < n; ++e, m += hil_direct_stride[kind])
  HIL_EACH(HIL_ROWF) q[m[0]] = d_qp->a[m[1]] * fI[m[2]];
  HIL_EACH(HIL_NEGROWF) q[m[0]] = (-1.0 * d_qp->lba[m[1]]) * fI[m[2]];
  HIL_EACH(HIL_COPY) q[m[0]] = d_qp->a[m[1]];
  HIL_EACH(HIL_HALF_H) q[m[0]] = 0.5 * d_qp->h[m[1]];
  HIL_EACH(HIL_HALF_G) q[m[0]] = 0.5 * d_qp->g[m[1]];
  HIL_EACH(HIL_LG) { v = d_qp->lba[m[1]]; if (v < -inf) v = -inf; q[m[0]] = v; }
  HIL_EACH(HIL_UG) { v = d_qp->uba[m[1]]; if (v > inf) v = inf; q[m[0]] = -1.0 * v; }
  HIL_EACH(HIL_LB) { v = 0.0 + 1.0 * d_qp->lbx[m[1]]; if (v < -inf) v = -inf; q[m[0]] = v; }
  HIL_EACH(HIL_UB) { v = 0.0 + 1.0 * d_qp->ubx[m[1]]; if (v > inf) v = inf; q[m[0]] = -1.0 * v; }
#undef HIL_EACH
}
/* a dense block HPIPM reads; row-scaled ones have stage blocks of nx[k+1] rows and nx[k] (cols 0),
   nu[k] (1) or 1 (2) columns */
struct hil_gathered { casadi_real* y; casadi_int n; int slot, kind, want; casadi_real** blocks; int cols; };
struct hil_bounds { casadi_real* y; const casadi_int* sp_x; const casadi_int* sp_y; int kind; casadi_real** h;
                    const int* nb; int** idx; };
/* the map of the direct fill (module docstring, 2); 0 when found, HPIPM's memory then holds tags */
static int hil_direct_build(struct casadi_hpipm_data* d, struct d_ocp_qp* qp, void* mem, int size) {
  const struct casadi_hpipm_prob* p = d->prob;
  int N = (int) p->N, ntag = 0, e = 0, a, c, k, i, t, ok = 1, cap[HIL_KINDS] = {0};
  int *o_kind, *o_src, *o_row, *o_want, *seen;
  casadi_real* q = (casadi_real*) mem;
  struct hil_gathered G[] = {@GATHERED@};
  struct hil_bounds B[] = {@BOUNDS@};
  int nG = (int) (sizeof G / sizeof G[0]), nB = (int) (sizeof B / sizeof B[0]);
  for (a = 0; a < nG; ++a) { if (!hil_gather_map[G[a].slot]) return 1; ntag += (int) G[a].n; }
  for (a = 0; a < nB; ++a) for (k = 0; k <= N; ++k) ntag += (int) B[a].nb[k];
  o_kind = (int*) malloc(5 * (ntag ? ntag : 1) * sizeof(int));
  if (!o_kind) return 1;
  o_src = o_kind + ntag; o_row = o_src + ntag; o_want = o_row + ntag; seen = o_want + ntag;
  for (e = 0; e < ntag; ++e) { o_src[e] = -1; o_row[e] = -1; seen[e] = 0; }
  e = 0;
  for (a = 0; a < nG; ++a) {        /* the gathered blocks: input entry from the gather's map */
    const int* m = hil_gather_map[G[a].slot];
    for (c = 0; c < hil_gather_copies[G[a].slot]; ++c) o_src[e + m[2 * c]] = m[2 * c + 1];
    if (G[a].blocks) for (k = 0; k < N; ++k) {   /* row-scaled: the row of each entry */
      int off = (int) (G[a].blocks[k] - G[a].y), rows = (int) p->nx[k + 1];
      int cols = G[a].cols == 0 ? p->nx[k] : G[a].cols == 1 ? p->nu[k] : 1;
      for (i = 0; i < rows * cols; ++i) o_row[e + off + i] = (int) (d->hI[k] - d->I) + i % rows;
    }
    for (i = 0; i < G[a].n; ++i) {
      o_kind[e + i] = G[a].kind; o_want[e + i] = G[a].want;
      G[a].y[i] = HIL_TAG0 + 1 + (e + i);
    }
    e += (int) G[a].n;
  }
  for (a = 0; a < nB; ++a) {        /* the boxes: input entry from the dense transfer, probed with indices */
    casadi_int nx = B[a].sp_x[0] * B[a].sp_x[1], ny = B[a].sp_y[0] * B[a].sp_y[1];
    casadi_real* ix = (casadi_real*) malloc((nx + ny + 1) * sizeof(casadi_real));
    casadi_real* iy = ix + nx;
    if (!ix) { free(o_kind); return 1; }
    for (i = 0; i < nx; ++i) ix[i] = (casadi_real) (i + 1);
    for (i = 0; i < ny; ++i) iy[i] = 0;
    casadi_hpipm_dense_transfer(1.0, ix, B[a].sp_x, iy, B[a].sp_y, d->pv);
    for (k = 0; k <= N; ++k) for (i = 0; i < B[a].nb[k]; ++i, ++e) {
      casadi_real s = iy[(B[a].h[k] - B[a].y) + B[a].idx[k][i]];
      o_src[e] = s > 0 ? (int) s - 1 : -1;
      o_kind[e] = B[a].kind; o_want[e] = 1;
      B[a].h[k][i] = HIL_TAG0 + 1 + e;
    }
    free(ix);
  }
  for (e = 0; e < ntag; ++e) cap[o_kind[e]] += o_want[e];
  for (k = 0; k < HIL_KINDS; ++k) {
    free(hil_direct_map[k]);
    hil_direct_map[k] = (int*) malloc((cap[k] ? cap[k] : 1) * hil_direct_stride[k] * sizeof(int));
    hil_direct_n[k] = 0;
    if (!hil_direct_map[k]) ok = 0;
  }
  hil_direct_nI = (int) casadi_sp_nnz(p->Isp);
  free(hil_direct_fI);
  hil_direct_fI = (casadi_real*) malloc((hil_direct_nI ? hil_direct_nI : 1) * sizeof(casadi_real));
  if (!hil_direct_fI) ok = 0;
  if (ok) {
@SET_ALL@
  }
  for (t = 0; ok && t < size / (int) sizeof(casadi_real); ++t) {   /* where HPIPM keeps each tag */
    casadi_real v = q[t], u = fabs(v) - (HIL_TAG0 + 1);
    int neg = v < 0, *row;
    if (!(u >= 0 && u < ntag) || u != (casadi_real) (int) u) continue;
    e = (int) u;
    if (neg != (o_kind[e] == HIL_UG || o_kind[e] == HIL_UB)) ok = 0;
    if (++seen[e] > o_want[e] || o_src[e] < 0) continue;       /* no input: stays as the original left it */
    row = hil_direct_map[o_kind[e]] + hil_direct_stride[o_kind[e]] * hil_direct_n[o_kind[e]]++;
    row[0] = t; row[1] = o_src[e];
    if (hil_direct_stride[o_kind[e]] == 3) { row[2] = o_row[e]; if (o_row[e] < 0 || o_row[e] >= hil_direct_nI) ok = 0; }
  }
  for (e = 0; e < ntag; ++e) if (seen[e] != o_want[e]) ok = 0;
  free(o_kind);
  return !ok;
}
/* the conversion into HPIPM: the direct fill once checked, else the original (module docstring) */
static int hil_qp_in(struct casadi_hpipm_data* d, struct d_ocp_qp* qp, void* mem, int size) {
  int rc;
  if (hil_direct_state == 2 && hil_direct_on) {
    if (hil_qp_keep(d)) return 1;
    hil_direct_fill(d, mem);
    return 0;
  }
  if (hil_direct_state == 1) {      /* from the same memory both ways; the original's result is kept */
    char* saved = (char*) malloc(2 * (size_t) size);
    if (!saved) { hil_direct_state = -1; return hil_qp_convert(d, qp); }
    memcpy(saved, mem, size);
    if (hil_qp_keep(d)) { free(saved); return 1; }
    hil_direct_fill(d, mem);
    memcpy(saved + size, mem, size);
    memcpy(mem, saved, size);
    rc = hil_qp_convert(d, qp);
    hil_direct_state = memcmp(mem, saved + size, size) ? -1 : 2;
    free(saved);
    return rc;
  }
  rc = hil_qp_convert(d, qp);
  if (rc || hil_direct_state != 0) return rc;
  hil_direct_state = hil_direct_build(d, qp, mem, size) ? -1 : 1;
  return hil_qp_convert(d, qp);     /* the map's tags out of HPIPM's memory again */
}
int hil_qp_direct_state(void) { return hil_direct_state; }
void hil_qp_set_direct(int on) { hil_direct_on = on; }
"""
_CALL = ("    if (!hil_hpipm_ready) hil_direct_state = 0;   /* new HPIPM structures: map them again (patch 11) */\n"
         "    if (hil_qp_in(d, &qp, qp_mem, qp_size)) return 1;\n")


def patch_direct_fill(src: str) -> str:
    """Patch 11 (module docstring)."""
    start = src.find(_HPIPM_FN)
    if start < 0 or src.count(_HPIPM_FN) != 1:
        raise PatchError("direct fill: casadi_hpipm_solve not found exactly once")
    end = src.find("\n}\n", start)
    body = src[start:end]
    gathers = list(_GATHER.finditer(body))
    set_all = list(_SET_ALL.finditer(body))
    if not gathers or len(set_all) != 1 or "qp_mem" not in body[:gathers[0].start()]:
        raise PatchError("direct fill: the gathers (patch 6), one d_ocp_qp_set_all(..., &qp) and qp_mem before them "
                    "expected in casadi_hpipm_solve")
    b0, b1 = gathers[0].start(), set_all[0].end()
    block = body[b0:b1]
    if any(g.start() > b1 for g in gathers):
        raise PatchError("direct fill: a gather after d_ocp_qp_set_all")
    rest, kept, table = block, [], []
    for g in gathers:
        dst = g.group("dst")
        rest = rest.replace(g.group(0), "", 1)
        if dst in _KEPT_GATHERS and g.group("src") == _KEPT_GATHERS[dst]:
            kept.append(g.group(0))
        elif dst in _GATHERED and (g.group("src"), g.group("factor"), g.group("scale")) == _GATHERED[dst][:3]:
            _, _, _, kind, blocks, cols, want = _GATHERED[dst]
            table.append(f"{{{dst}, casadi_sp_nnz({g.group('sp')}), {g.group('slot')}, {kind}, {want}, {blocks or 0}, "
                         f"{cols if cols is not None else -1}}}")
        elif dst not in _UNREAD:
            raise PatchError(f"direct fill: unexpected gather {g.group(0).strip()!r}")
    found = {g.group("dst") for g in gathers}
    if found != set(_GATHERED) | set(_KEPT_GATHERS) | _UNREAD:
        raise PatchError(f"direct fill: gathers into {sorted(found)}, expected {sorted(set(_GATHERED) | set(_KEPT_GATHERS) | _UNREAD)}")
    bounds = []
    for t in _TRANSFER.finditer(block):
        want = _BOUNDS.get(t.group("dst"))
        if want is None or want[0] != t.group("src"):
            raise PatchError(f"direct fill: unexpected dense transfer {t.group(0).strip()!r}")
        _, kind, h, nb, idx = want
        bounds.append(f"{{{t.group('dst')}, {t.group('spx')}, {t.group('spy')}, {kind}, {h}, {nb}, {idx}}}")
        rest = rest.replace(t.group(0), "", 1)
    if len(bounds) != len(_BOUNDS):
        raise PatchError(f"direct fill: {len(bounds)} dense transfers of the bounds, expected {len(_BOUNDS)}")
    for line in _KEPT:
        if rest.count(line) != 1:
            raise PatchError(f"direct fill: expected the line {line.strip()!r} once")
        kept.append(line)
        rest = rest.replace(line, "", 1)
    for piece in _REPLACED:
        if rest.count(piece) != 1:
            raise PatchError(f"direct fill: expected {piece.strip().splitlines()[0]!r} once in the conversion")
        rest = rest.replace(piece, "", 1)
    if _COMPACT_HEAD in rest:               # patch 7's compaction, comment and loop
        c0 = rest.index(_COMPACT_HEAD)
        c1 = rest.index("    }\n", c0) + len("    }\n")
        rest = rest[:c0] + rest[c1:]
    rest = rest.replace(set_all[0].group(0), "", 1)
    if rest.strip():
        raise PatchError(f"direct fill: unknown statements in the QP data conversion: {rest.strip()[:200]!r}")
    sep = ",\n    "
    helper = (_C.replace("@DECLS@", _DECLS).replace("@BLOCK@", block.replace("&qp);\n", "qp);\n"))
              .replace("@KEPT@", "".join(kept)).replace("@GATHERED@", "\n    " + sep.join(table))
              .replace("@BOUNDS@", "\n    " + sep.join(bounds))
              .replace("@SET_ALL@", set_all[0].group(0).replace("&qp);", "qp);").rstrip("\n")))
    body = body[:b0] + _CALL + body[b1:]
    return src[:start] + helper + body + src[end:]
