"""Campaign report: our runs beside the paper's published numbers.

`write_report(results, out_dir)` writes out_dir/report.md (with PNG charts beside it) and
out_dir/results.json {"runs": [...]}. A run dict carries at least set, scenario, controller,
collision, dtc_m, overshoot_pct, deadline_misses, solve_ms_p99, ok (False for a failed run,
with `error`) and whatever else `tools.analyze.analyze` returned. Runs are placed by their
ScenarioInfo fields (set_id, speed_set_mps, mu_nominal, wind_speed_mps, c2_mps2; from
run["scenario"] when it is a dict, else run["scenario_info"]); only when those are missing
(e.g. a run that failed before its trace existed) is the scenario name parsed
(set1_v090, set2_mu08, set3_w30, set4_c2_05, prebrake, nominal).
"""

import json
import math
from datetime import UTC, datetime
from pathlib import Path

from tools import paper
from tools.report_placement import close_to, controller_of, is_ok, pick_run, placement, scenario_name

REQUIRED_KEYS = ("set", "scenario", "controller", "collision", "dtc_m", "overshoot_pct", "deadline_misses",
                 "solve_ms_p99", "ok")
# ---------------------------------------------------------------------------------------------
# formatting

def _f(v, nd=2):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "–" if not math.isfinite(x) else f"{x:.{nd}f}"


def _cell(run, key, nd=2):
    if run is None:
        return "–"
    if not is_ok(run):
        return "failed"
    v = run.get(key)
    s = _f(v, nd)
    if key == "dtc_m" and run.get("collision"):
        s = f"{_f(v if v is not None else 0.0, nd)} (collision)"
    return s


def _vs(ours, theirs, nd=2):
    """'ours / paper (Δ)'."""
    if theirs is None:
        return f"{_f(ours, nd)} / –"
    if ours is None or (isinstance(ours, float) and not math.isfinite(ours)):
        return f"– / {_f(theirs, nd)}"
    return f"{_f(ours, nd)} / {_f(theirs, nd)} ({float(ours) - float(theirs):+.{nd}f})"


def _table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def _value(run, key):
    if run is None or not is_ok(run):
        return None
    v = run.get(key)
    try:
        return float(v) if v is not None else None
    except (TypeError, ValueError):
        return None


def _clean(v):
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if hasattr(v, "item") and callable(v.item):      # numpy scalars
        return _clean(v.item())
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    return str(v)


# ---------------------------------------------------------------------------------------------
# sections

def _nominal_run(runs, controller):
    for pred in (lambda p: p["set"] == "nominal",
                 lambda p: p["set"] == "3" and close_to(p["wind_kmh"], 0.0, 0.5),
                 lambda p: p["set"] == "4" and close_to(p["c2"], 5.0),
                 lambda p: p["set"] == "1" and close_to(p["speed_kmh"], 90.0, 0.5)):
        r = pick_run(runs, controller, pred)
        if r is not None:
            return r
    return None


def _section_nominal(runs):
    lines = ["## Nominal case (90 km/h, mu = 0.9) against paper §7.1", "",
             "Cells: ours / paper (ours − paper). Our y RMS is NRMSE (RMS / max|y_ref| × 100); the paper's "
             "denominator is not stated.", ""]
    rows = []
    for c in paper.CONTROLLERS:
        r = _nominal_run(runs, c)
        p = paper.NOMINAL[c]
        if r is not None and not is_ok(r):
            rows.append([paper.CONTROLLER_LABELS[c], "failed", "failed", "failed", scenario_name(r)])
            continue
        rows.append([paper.CONTROLLER_LABELS[c], _vs(_value(r, "dtc_m"), p["dtc_m"]),
                     _vs(_value(r, "overshoot_pct"), p["overshoot_pct"]),
                     _vs(_value(r, "y_nrmse_pct"), p["y_rms_pct"]), scenario_name(r) if r else "no run"])
    return lines + _table(["controller", "DTC [m]", "M_p [%]", "y RMS [%]", "our run"], rows) + [""]


def _section_table(runs, title, columns, paper_rows, set_id, key_field, key_label, fmt_key, ours_keys):
    lines = [title, "", "Integrated NMPC (planar) only, as in the paper. Cells: ours / paper (ours − paper).", ""]
    header = [key_label] + [lbl for lbl, _ in ours_keys]
    rows = []
    for prow in paper_rows:
        pv = dict(zip(columns, prow))
        key = prow[0]
        r = pick_run(runs, "planar", lambda p, key=key: p["set"] == set_id and close_to(p[key_field], key, 0.5 if key_field ==
                                                                            "wind_kmh" else 1e-3))
        if r is not None and not is_ok(r):
            rows.append([fmt_key(key)] + ["failed"] * len(ours_keys))
            continue
        cells = [fmt_key(key)]
        for (_, (our_key, paper_key)) in ours_keys:
            cells.append(_vs(_value(r, our_key), pv[paper_key]))
        rows.append(cells)
    return lines + _table(header, rows) + [""]


def _series(runs, set_id, field, xs, key):
    out = {}
    for c in paper.CONTROLLERS:
        vals = []
        for x in xs:
            r = pick_run(runs, c, lambda p, x=x: p["set"] == set_id and close_to(p[field], x, 0.5 if field != "mu" else 1e-3))
            v = _value(r, key)
            vals.append(math.nan if v is None else v)
        out[paper.CONTROLLER_LABELS[c]] = (list(xs), vals)
    return out


def _section_figure(runs, out_dir, fig, set_id, field, xs, xlabel, bar, notes):
    from tools import plots
    lines = [f"## Fig. {fig}: DTC and overshoot, Set {set_id} over {xlabel}", "",
             "The paper publishes these only as charts (no numbers, the paper's Sec. 7); the qualitative claims are "
             "checked below.", ""]
    header = [xlabel] + [f"DTC {c} [m]" for c in paper.CONTROLLERS] + [f"M_p {c} [%]" for c in paper.CONTROLLERS]
    rows = []
    for x in xs:
        row = [f"{x:g}"]
        for key in ("dtc_m", "overshoot_pct"):
            for c in paper.CONTROLLERS:
                r = pick_run(runs, c, lambda p, x=x: p["set"] == set_id and close_to(p[field], x, 0.5 if field != "mu" else 1e-3))
                row.append(_cell(r, key))
        rows.append(row)
    lines += _table(header, rows) + [""]
    images = []
    for key, label in (("dtc_m", "DTC [m]"), ("overshoot_pct", "M_p [%]")):
        series = _series(runs, set_id, field, xs, key)
        if all(all(math.isnan(v) for v in ys) for _, ys in series.values()):
            continue
        try:
            path = plots.kpi_lines(out_dir / f"fig{fig}_{key}.png", series, xlabel, label,
                                   f"Set {set_id}: {label} (cf. paper Fig. {fig})", bar=bar)
            images.append(path.name)
        except Exception as exc:  # a chart must never sink the report
            notes.append(f"chart fig{fig}_{key} not drawn: {exc}")
    lines += [f"![Fig. {fig} {name}]({name})" for name in images] + [""]
    return lines


def _claims(runs):
    s1 = lambda r: placement(r)["set"] == "1"   # noqa: E731
    s12 = lambda r: placement(r)["set"] in ("1", "2")  # noqa: E731
    ok = [r for r in runs if is_ok(r)]
    by_case = {}
    for r in ok:
        if s12(r):
            p = placement(r)
            by_case.setdefault((p["set"], p["speed_kmh"], p["mu"]), {})[controller_of(r)] = r
    results = []
    # 1. highest DTC in every case
    cases = [c for c in by_case.values() if "planar" in c and len(c) > 1]
    if cases:
        holds = all((_value(c["planar"], "dtc_m") or 0.0) >= max((_value(v, "dtc_m") or 0.0) for v in c.values())
                    for c in cases)
        results.append(("nmpc_highest_dtc", "holds" if holds else "does not hold", f"{len(cases)} cases"))
    else:
        results.append(("nmpc_highest_dtc", "n/a", "no Set 1/2 case with the NMPC and a benchmark"))
    # 2. collisions at 100 km/h
    at100 = {controller_of(r): r for r in ok if s1(r) and close_to(placement(r)["speed_kmh"], 100.0, 0.5)}
    if at100:
        parts = [f"{c}: {'collision' if bool(r.get('collision')) else 'no collision'}" for c, r in sorted(at100.items())]
        holds = (not at100.get("planar", {}).get("collision", False)) and all(
            bool(at100[c].get("collision")) for c in ("nl-bicycle", "lin-bicycle") if c in at100)
        results.append(("benchmarks_collide_100", "holds" if holds else "does not hold", "; ".join(parts)))
    else:
        results.append(("benchmarks_collide_100", "n/a", "no Set 1 run at 100 km/h"))
    # 3. linear vs nonlinear bicycle
    pairs = [c for c in by_case.values() if "lin-bicycle" in c and "nl-bicycle" in c]
    if pairs:
        dtc_ge = sum((_value(c["lin-bicycle"], "dtc_m") or 0) >= (_value(c["nl-bicycle"], "dtc_m") or 0) for c in pairs)
        mp_gt = sum((_value(c["lin-bicycle"], "overshoot_pct") or 0) > (_value(c["nl-bicycle"], "overshoot_pct") or 0)
                    for c in pairs)
        holds = dtc_ge == len(pairs) and mp_gt == len(pairs)
        results.append(("linear_dtc_above_nl", "holds" if holds else "does not hold",
                        f"linear DTC >= nl in {dtc_ge}/{len(pairs)}, linear M_p > nl in {mp_gt}/{len(pairs)}"))
    else:
        results.append(("linear_dtc_above_nl", "n/a", "no case with both benchmarks"))
    # 4. small NMPC overshoot
    mps = [_value(r, "overshoot_pct") for r in ok if s12(r) and controller_of(r) == "planar"]
    mps = [m for m in mps if m is not None]
    if mps:
        results.append(("nmpc_overshoot_small", "holds" if max(mps) <= 5.0 else "does not hold",
                        f"max {max(mps):.2f} % over {len(mps)} runs (threshold 5 %)"))
    else:
        results.append(("nmpc_overshoot_small", "n/a", "no NMPC run in Sets 1/2"))
    text = dict(paper.FIG8_9_CLAIMS)
    lines = ["## The paper's Fig. 8/9 statements against our runs", ""]
    lines += _table(["statement (paper §7.1)", "ours", "evidence"], [[text[k], v, e] for k, v, e in results])
    return lines + [""]


def _section_best_by_set(runs):
    """Per set: does the integrated NMPC avoid the lead everywhere and have the best DTC of the
    controllers in every run (the paper's headline), and by how much where it does not?"""
    lines = ["## Per set: collisions and the best DTC", "",
             "Best DTC: the integrated NMPC's DTC is the highest of the controllers run for that scenario. "
             "Shortfall: the largest amount by which another controller's DTC exceeds the NMPC's.", ""]
    cases = {}
    for r in runs:
        if is_ok(r):
            cases.setdefault((placement(r)["set"], scenario_name(r)), {})[controller_of(r)] = r
    rows = []
    for set_name in ("1", "2", "3", "4", "prebrake", "nominal", "other"):
        group = {k: v for k, v in cases.items() if k[0] == set_name and "planar" in v}
        if not group:
            continue
        collisions = {}
        best, shortfalls = 0, []
        for (_, name), by_ctrl in sorted(group.items()):
            for ctrl, run in by_ctrl.items():
                collisions[ctrl] = collisions.get(ctrl, 0) + bool(run.get("collision"))
            ours = _value(by_ctrl["planar"], "dtc_m") or 0.0
            top_ctrl, top = max(((c, _value(v, "dtc_m") or 0.0) for c, v in by_ctrl.items()), key=lambda cv: cv[1])
            if top <= ours + 1e-12:
                best += 1
            else:
                shortfalls.append(f"{name}: {top_ctrl} +{(top - ours) * 1000:.1f} mm")
        rows.append([set_name, str(len(group)), ", ".join(f"{c} {n}" for c, n in sorted(collisions.items())),
                     f"{best}/{len(group)}", "; ".join(shortfalls) or "–"])
    lines += _table(["set", "runs", "collisions", "NMPC best DTC", "where not: shortfall"], rows)
    return lines + [""]


def _section_solve(runs, out_dir, notes):
    from tools import plots
    lines = ["## Solve time per run (cf. paper Fig. 11)", "",
             "ECU-reported solver wall time per cycle (ECU_STATUS solve_time) against the 35 ms cycle.", ""]
    rows, labels, p50, p99, mx = [], [], [], [], []
    for r in runs:
        label = f"{controller_of(r)}:{scenario_name(r)}"
        if not is_ok(r):
            rows.append([controller_of(r), scenario_name(r), "failed", "–", "–", "–", "–"])
            continue
        rows.append([controller_of(r), scenario_name(r), _f(r.get("solve_ms_p50")), _f(r.get("solve_ms_p99")),
                     _f(r.get("solve_ms_max")), _f(r.get("deadline_misses"), 0), _f(r.get("cycles"), 0)])
        if r.get("solve_ms_p99") is not None:
            labels.append(label)
            p50.append(_value(r, "solve_ms_p50") or math.nan)
            p99.append(_value(r, "solve_ms_p99") or math.nan)
            mx.append(_value(r, "solve_ms_max") or math.nan)
    lines += _table(["controller", "scenario", "p50 [ms]", "p99 [ms]", "max [ms]", "deadline misses", "cycles"], rows)
    if labels:
        try:
            path = plots.solve_time_bars(out_dir / "solve_times.png", labels, p50, p99, mx, 35.0)
            lines += ["", f"![solve times]({path.name})"]
        except Exception as exc:
            notes.append(f"solve-time chart not drawn: {exc}")
    return lines + [""]


def _section_runs(runs):
    lines = ["## All runs", ""]
    rows = []
    for r in runs:
        p = placement(r)
        rows.append([p["set"] or "?", scenario_name(r), controller_of(r), "ok" if is_ok(r) else "**failed**",
                     _cell(r, "collision"), _cell(r, "dtc_m"), _cell(r, "overshoot_pct"), _cell(r, "settling_s"),
                     _cell(r, "rise_s"), _cell(r, "y_nrmse_pct"), _cell(r, "d_off_m"), _cell(r, "ay_max_mps2"),
                     _cell(r, "beta_max_deg"), _cell(r, "brake_after_settling_nm", 0), _cell(r, "brake_differential_end_nm", 0),
                     _cell(r, "deadline_misses"), _cell(r, "solve_ms_p99"),
                     "" if is_ok(r) else str(r.get("error") or "failed").replace("|", "/").splitlines()[0][:120]])
    lines += _table(["set", "scenario", "controller", "status", "collision", "DTC [m]", "M_p [%]", "T_s [s]",
                     "T_r [s]", "y NRMSE [%]", "D_off [m]", "a_y,max [m/s²]", "β max [deg]", "T_b after T_s [N m]",
                     "ΔT_b end [N m]", "misses",
                     "solve p99 [ms]", "error"], rows)
    failed = [r for r in runs if not is_ok(r)]
    lines += ["", "### Failed runs", ""]
    if failed:
        lines += [f"- {controller_of(r)} / {scenario_name(r)}: {r.get('error') or 'failed (no error text)'}"
                  for r in failed]
    else:
        lines.append("None.")
    return lines + [""]


DEFINITIONS_MD = """## KPI definitions used here

- **Time base**: control KPIs on plant simulation time, from the lane-change trigger (CG x reaches the
  announced trigger_x) to the end of the run; timing KPIs on the CAN frame timestamps.
- **M_p** (overshoot) = max(0, max y − y_final) / |y_final − y_trigger| × 100 on the lateral position, with
  y_final the last value of y (MATLAB `stepinfo` default; docs/kpis.md §2 assumption).
- **T_r** (rise time): 10 % → 90 % of the step y_trigger → y_final.
- **T_s** (settling time): from the trigger until |y − y_final| stays within 2 % of the step.
- **T_b after T_s**: the peak actual brake torque of any wheel from the settling instant (trigger + T_s) to the
  end; **ΔT_b end**: |(T_fl + T_rl) − (T_fr + T_rr)| at the end of the run (docs/kpis.md §2.1).
- **RMS** = sqrt(mean(e²)) of y − y_ref, ψ − ψ_ref and r − r_ref (paper Eq. 29), with the reference rebuilt from
  the announced scenario (dbc/reference.py: logistic in x, evaluated at the measured x and v_x). **NRMSE** =
  RMS / max|reference| × 100; the "y RMS [%]", "ψ RMS [%]", "ψ̇ RMS [%]" columns are NRMSE.
- **DTC**: lateral distance between the lead vehicle's left-rear corner and the SV's right-front corner when that
  corner reaches the lead's rear (paper Fig. 5); SV 1.8 m wide, CG to front 1.95 m, CG to rear 2.65 m
  (docs/scenarios.md §2 assumptions); any overlap of the yaw-oriented SV rectangle with the lead's rectangle is a
  collision, and then DTC = 0.
- **D_off** = y_ref − y at the end of the run. **a_y,max** = max |a_y| (accelerometer on the bus).
- **β** = atan(v_y / v_x); β̇ by central differences.
- **deadline misses / fallback cycles**: increments of the ECU's cumulative counters over the trace.
"""

NOTES_MD = """## Why our numbers may differ from the paper

- **Plant**: the paper's plant is IPG CarMaker with Delft-Tyre 6.2 and a validated steering model; ours is the
  project's own double-track plant with Magic-Formula tyres (plant/). Tyre saturation, steering dynamics and
  brake hydraulics differ, so absolute DTC and overshoot differ.
- **Reference**: the sigmoid's exact form and the meaning of C1/C2 are not in the paper; we use a logistic in x
  with C1 = 3.5 m and C2 read as the reference's peak lateral acceleration (docs/scenarios.md §3). The lead
  geometry, the 30 m trigger and the inflection point are assumptions, which shifts DTC directly.
- **T_r**: the paper's T_r = 0.53 s with a_y,max = 5.83 m/s² is only possible for a ≈ 0.9 m lateral shift, so
  its T_r cannot be a 10–90 % rise of the full lane change (docs/scenarios.md §3 consistency warning). Do not
  expect our 10–90 % T_r to match.
- **RMS normalisation**: the paper reports RMS in percent without stating the denominator; its ψ̇ RMS values
  of 36–500 % point to a near-zero denominator such as the mean of the reference, and Tables 6 and 7 give
  different RMS for the same nominal run (docs/kpis.md §2). Ours is RMS / max|ref| × 100; the raw RMS values are
  in results.json (y_rms_m, psi_rms_rad, r_rms_radps).
- **Settling band and overshoot reference** are not stated in the paper; ours are MATLAB `stepinfo` defaults.
- **Benchmarks**: the paper's Sec. 4.1 linear-MPC details are missing; our benchmark controllers follow the
  docs/scenarios.md §5 assumptions.
"""


def write_report(results: list, out_dir) -> Path:
    from tools.report_limit import limit_set_section
    from tools.report_paper import paper_fit_section
    """Write out_dir/report.md (+ PNG charts) and out_dir/results.json; returns the report path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    for r in results:
        r = dict(r)
        for key in REQUIRED_KEYS:
            r.setdefault(key, None)
        if r["ok"] is None:
            r["ok"] = "error" not in r or not r.get("error")
        if r["set"] is None:
            r["set"] = placement(r)["set"]
        runs.append(r)
    notes = []
    n_failed = sum(not is_ok(r) for r in runs)
    lines = ["# HIL NMPC campaign report", "",
             f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}: {len(runs)} runs, "
             f"{len(runs) - n_failed} ok, {n_failed} failed. Reference: Chowdhri et al. 2021, Control Eng. Practice "
             "106, 104654 (https://doi.org/10.1016/j.conengprac.2020.104654, Sec. 7).", ""]
    lines += _section_nominal(runs)
    lines += _section_table(runs, "## Table 6: Set 3, lateral wind (paper Table 6)", paper.TABLE6_COLUMNS,
                            paper.TABLE6, "3", "wind_kmh", "v_w [km/h]", lambda k: f"{k:g}",
                            [("M_p [%]", ("overshoot_pct", "overshoot_pct")), ("T_s [s]", ("settling_s", "settling_s")),
                             ("T_r [s]", ("rise_s", "rise_s")), ("y RMS [%]", ("y_nrmse_pct", "y_rms_pct")),
                             ("ψ RMS [%]", ("psi_nrmse_pct", "psi_rms_pct")),
                             ("ψ̇ RMS [%]", ("r_nrmse_pct", "r_rms_pct")), ("DTC [m]", ("dtc_m", "dtc_m")),
                             ("D_off [m]", ("d_off_m", "d_off_m"))])
    lines += _section_table(runs, "## Table 7: Set 4, aggressiveness C2 (paper Table 7)", paper.TABLE7_COLUMNS,
                            paper.TABLE7, "4", "c2", "C2 [–]", lambda k: f"{k:g}",
                            [("M_p [%]", ("overshoot_pct", "overshoot_pct")), ("T_s [s]", ("settling_s", "settling_s")),
                             ("T_r [s]", ("rise_s", "rise_s")), ("y RMS [%]", ("y_nrmse_pct", "y_rms_pct")),
                             ("ψ RMS [%]", ("psi_nrmse_pct", "psi_rms_pct")),
                             ("ψ̇ RMS [%]", ("r_nrmse_pct", "r_rms_pct")),
                             ("a_y,max [m/s²]", ("ay_max_mps2", "ay_max_mps2"))])
    lines += _section_figure(runs, out_dir, 8, "1", "speed_kmh", paper.SET1_SPEEDS_KMH, "speed [km/h]", False, notes)
    lines += _section_figure(runs, out_dir, 9, "2", "mu", paper.SET2_MUS, "mu [–]", True, notes)
    lines += _claims(runs)
    lines += _section_best_by_set(runs)
    lines += limit_set_section(runs, out_dir)       # Set 6, when the campaign ran it (tools/report_limit.py)
    lines += paper_fit_section(runs, out_dir)       # the paper-fit family, likewise (tools/report_paper.py)
    lines += ["## Other paper statements (qualitative)", ""] + [f"- {q}" for q in paper.QUALITATIVE] + [""]
    lines += _section_solve(runs, out_dir, notes)
    lines += _section_runs(runs)
    lines += [DEFINITIONS_MD, NOTES_MD]
    if notes:
        lines += ["## Report notes", ""] + [f"- {n}" for n in notes] + [""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    (out_dir / "results.json").write_text(json.dumps({"runs": _clean(runs)}, indent=2), encoding="utf-8")
    return path
