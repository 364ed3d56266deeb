"""Report section for Set 6 (the limit set beyond the paper): the NMPC against both baselines,
checked against the issue's goals. Kept apart from tools/report.py so that module only has to
call `limit_set_section(runs, out_dir)` and append the lines it returns.

Goals (per run of the 18): no NMPC collision where either baseline avoids the lead; NMPC
overshoot <= 10 %; NMPC best DTC (a collision counts as DTC 0) in at least 14 runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tools.plots import _save, plt

SET_LIMIT = 6
CONTROLLERS = ("planar", "nl-bicycle", "lin-bicycle")
OVERSHOOT_GOAL_PCT = 10.0
BEST_DTC_GOAL = 14


def _dtc(r) -> float:
    return 0.0 if r.get("collision") or r.get("dtc_m") is None else float(r["dtc_m"])


def limit_set_table(runs) -> tuple[list[dict], dict]:
    """Rows per Set 6 scenario ({scenario, speed_kph, mu, c2, per controller run}) and the goal check."""
    by: dict = {}
    for r in runs:
        if r.get("ok") and str(r.get("set")) == str(SET_LIMIT):
            by.setdefault(r["scenario"], {})[r["controller"]] = r
    rows, best, missed_col, missed_mp, incomplete = [], [], [], [], []
    for name in sorted(by):
        runs_c = by[name]
        if any(c not in runs_c for c in CONTROLLERS):
            incomplete.append(name)
            continue
        info = runs_c["planar"].get("scenario_info") or {}
        p = runs_c["planar"]
        base = [runs_c[c] for c in CONTROLLERS[1:]]
        is_best = _dtc(p) >= max(_dtc(b) for b in base)
        if is_best:
            best.append(name)
        if p.get("collision") and any(not b.get("collision") for b in base):
            missed_col.append(name)
        if (p.get("overshoot_pct") or 0.0) > OVERSHOOT_GOAL_PCT:
            missed_mp.append(name)
        rows.append({"scenario": name, "speed_kph": info.get("speed_set_mps", float("nan")) * 3.6,
                     "mu": info.get("mu_nominal"), "c2": info.get("c2_mps2"), "best": is_best, **runs_c})
    check = {"runs": len(rows), "nmpc_best": len(best), "collision_goal_missed": missed_col,
             "overshoot_goal_missed": missed_mp, "incomplete": incomplete,
             "collisions": {c: sum(bool(r[c].get("collision")) for r in rows) for c in CONTROLLERS}}
    return rows, check


def _plot(rows, path: Path) -> Path:
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    x = np.arange(len(rows))
    for j, c in enumerate(CONTROLLERS):
        a1.bar(x + (j - 1) * 0.27, [_dtc(r[c]) for r in rows], 0.27, label=c)
        a2.bar(x + (j - 1) * 0.27, [r[c].get("overshoot_pct") or 0.0 for r in rows], 0.27, label=c)
    a1.set_ylabel("DTC [m] (0 = collision)")
    a2.set_ylabel("overshoot M_p [%]")
    a2.axhline(OVERSHOOT_GOAL_PCT, color="k", lw=0.8, ls=":")
    a2.set_xticks(x, [f"{r['speed_kph']:.0f}/{r['mu']:.1f}/{r['c2']:.0f}" for r in rows], rotation=60, fontsize=8)
    a2.set_xlabel("speed [km/h] / mu / C2")
    a1.set_title("Set 6: aggressive references at the limit")
    for a in (a1, a2):
        a.grid(alpha=0.3, axis="y")
    a1.legend(fontsize=8)
    return _save(fig, path)


def limit_set_section(runs, out_dir) -> list[str]:
    """Markdown lines of the Set 6 section (empty if the campaign has no Set 6 runs); writes set6.png."""
    rows, check = limit_set_table(runs)
    if not rows:
        return []
    png = _plot(rows, Path(out_dir) / "set6.png")
    lines = ["## Set 6: the limit set beyond the paper", "",
             "C2 6/8/10 (k from C2, gap and x_c scaled as in Set 4) at 100 and 80 km/h on mu 0.5/0.7/0.9. "
             "DTC [m] (X = collision), overshoot M_p [%], wheel locks.", "",
             "| v [km/h] | mu | C2 | " + " | ".join(f"{c} DTC | M_p | locks" for c in CONTROLLERS) + " | NMPC best |",
             "|---|---|---|" + "---|---|---|" * len(CONTROLLERS) + "---|"]
    for r in rows:
        cells = []
        for c in CONTROLLERS:
            rc = r[c]
            cells += [f"{_dtc(rc):.3f}{' X' if rc.get('collision') else ''}", f"{rc.get('overshoot_pct') or 0.0:.1f}",
                      f"{rc.get('wheel_lock_events', '')}"]
        lines.append(f"| {r['speed_kph']:.0f} | {r['mu']:.1f} | {r['c2']:.0f} | " + " | ".join(cells)
                     + f" | {'yes' if r['best'] else 'no'} |")
    ok1 = not check["collision_goal_missed"]
    ok2 = not check["overshoot_goal_missed"]
    ok3 = check["nmpc_best"] >= BEST_DTC_GOAL
    lines += ["", "Goals:", "",
              f"- no NMPC collision where a baseline avoids the lead: {'met' if ok1 else 'missed in ' + ', '.join(check['collision_goal_missed'])}"
              f" (collisions: " + ", ".join(f"{c} {n}" for c, n in check["collisions"].items()) + ")",
              f"- NMPC overshoot <= {OVERSHOOT_GOAL_PCT:.0f} %: {'met' if ok2 else 'missed in ' + ', '.join(check['overshoot_goal_missed'])}",
              f"- NMPC best DTC in >= {BEST_DTC_GOAL} of 18: {check['nmpc_best']} of {check['runs']} ({'met' if ok3 else 'missed'})"]
    if check["incomplete"]:
        lines.append(f"- incomplete (a controller's run missing or failed): {', '.join(check['incomplete'])}")
    lines += ["", f"![Set 6]({png.name})", ""]
    return lines


__all__ = ["limit_set_section", "limit_set_table"]
