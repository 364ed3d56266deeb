"""The plain-text summary of `hil analyze` (the JSON has every figure; this is what a person reads)."""


def fmt(v, spec=".3f", unit=""):
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f"{v:{spec}}{unit}"
    return str(v)


def format_summary(r: dict) -> str:
    lines = [f"trace {r['trace']}: {r['frames']} frames over {fmt(r['duration_s'], '.2f', ' s')}, "
             f"bus load {fmt(r['bus_load_pct'], '.1f', ' %')}",
             f"bad frames {r['bad_frames']}: " + (", ".join(f"{k} {v}" for k, v in r["bad_frame_kinds"].items() if v)
                                                    or "none") + f"; lost (counter gaps) {r['lost_frames']}"]
    if r.get("integrity") and r["integrity"] != "ok":
        why = r["notes"][0].split(": ", 1)[-1] if r["notes"] else "the KPIs below cannot be trusted"
        lines.insert(0, f"INTEGRITY {r['integrity'].upper()}: {why}")
    sc = r["scenario"]
    if sc:
        lines.append(f"scenario id {sc['scenario_id']} set {sc['set_id']}: v {sc['speed_set_mps'] * 3.6:.0f} km/h, "
                     f"mu {sc['mu_nominal']:.2f}, wind {sc['wind_speed_mps'] * 3.6:.0f} km/h, C2 {sc['c2_mps2']:g}")
    else:
        lines.append("scenario: none announced in the trace (control KPIs need the SCN_* frames)")
    lines.append("")
    lines.append(f"{'message':<16}{'count':>7}{'expect':>8}{'mean ms':>9}{'std ms':>8}{'p99|d|':>8}{'maxgap':>8}"
                 f"{'load %':>8}")
    for name, m in r["messages"].items():
        if not m["count"]:
            continue
        lines.append(f"{name:<16}{m['count']:>7}{fmt(m['expected_ms'], '.0f'):>8}{fmt(m['period_ms_mean'], '.2f'):>9}"
                     f"{fmt(m['jitter_ms_std'], '.2f'):>8}{fmt(m['jitter_ms_p99'], '.2f'):>8}"
                     f"{fmt(m['max_gap_ms'], '.1f'):>8}{fmt(m['bus_load_pct'], '.2f'):>8}")
    tm = r["timing"]
    tail = (f"; after the plant's end {r['tail_cycles']} more cycles ({r['tail_fault_cycles']} FAULT), "
            "left out of the statistics" if r.get("tail_cycles") else "")
    lines += ["", f"ECU: {r['cycles']} cycles{tail}, modes {tm['mode_counts'] or '-'}, solver {tm['solver_status_counts'] or '-'}",
              f"  command period mean {fmt(r['period_ms_mean'])} ms, p99 |dev from 35| {fmt(r['period_ms_p99_dev'])} ms, "
              f"max gap {fmt(r['period_ms_max_gap'])} ms (warm-up {tm['warmup_s']:g} s discarded)",
              f"  deadline misses {fmt(r['deadline_misses'], 'd')}, fallback cycles {fmt(r['fallback_cycles'], 'd')}, "
              f"overruns {fmt(tm['overruns'], 'd')}, stale inputs {fmt(tm['stale_inputs'], 'd')}, "
              f"skipped cycles {tm['skipped_cycles']}",
              f"  state->command latency p50 {fmt(r['latency_ms_p50'])} / p99 {fmt(r['latency_ms_p99'])} ms; "
              f"ECU cycle_latency p99 {fmt(r['cycle_latency_ms_p99'])} ms, input_age p99 {fmt(r['input_age_ms_p99'])} ms",
              f"  solve time p50 {fmt(r['solve_ms_p50'])} / p99 {fmt(r['solve_ms_p99'])} / max {fmt(r['solve_ms_max'])} ms"]
    lines.append("")
    if r["scenario"] and r["control"] and not r.get("track"):
        c = r["control"]
        lines += [f"control (from the trigger at t = {fmt(c.get('t_trigger_s'), '.2f')} s, simulation time):",
                  f"  DTC {fmt(r['dtc_m'])} m, collision {fmt(r['collision'])}"
                  f"{'' if r.get('kpis_trusted', True) else ' (NOT TRUSTED: integrity ' + r['integrity'] + ')'}, D_off {fmt(r['d_off_m'])} m, "
                  f"wheel locks {fmt(r.get('wheel_lock_events'))} {c.get('wheel_lock', {}).get('events', '')}",
                  f"  M_p {fmt(r['overshoot_pct'], '.2f')} %, T_s (2 %) {fmt(r['settling_s'], '.2f')} s, "
                  f"T_r (10-90 %) {fmt(r['rise_s'], '.2f')} s",
                  f"  brakes after T_s: actual peak {fmt(r.get('brake_after_settling_nm'), '.0f')} N m, commanded peak "
                  f"{fmt(r.get('brake_cmd_after_settling_nm'), '.0f')} N m, left-right difference at the end "
                  f"{fmt(r.get('brake_differential_end_nm'), '.0f')} N m",
                  f"  RMS y {fmt(r['y_rms_m'], '.4f')} m ({fmt(r['y_nrmse_pct'], '.2f')} %), psi "
                  f"{fmt(r['psi_rms_rad'], '.4f')} rad ({fmt(r['psi_nrmse_pct'], '.2f')} %), r "
                  f"{fmt(r['r_rms_radps'], '.4f')} rad/s ({fmt(r['r_nrmse_pct'], '.2f')} %)  [% = RMS / max|ref| * 100]",
                  f"  a_y max {fmt(r['ay_max_mps2'], '.2f')} m/s^2, beta max {fmt(r['beta_max_deg'], '.2f')} deg, "
                  f"beta rate max {fmt(r['beta_rate_max_degps'], '.1f')} deg/s"]
    elif r["control"]:
        lines.append(f"signals: a_y max {fmt(r['ay_max_mps2'], '.2f')} m/s^2, beta max {fmt(r['beta_max_deg'], '.2f')} "
                     f"deg, beta rate max {fmt(r['beta_rate_max_degps'], '.1f')} deg/s")
    tr = r.get("track")
    if tr:
        d, o = tr["dtc_m"], tr["overshoot_pct"]
        lines += [f"track: {tr['manoeuvres']} manoeuvres ({tr['by_direction']['left']} left, {tr['by_direction']['right']} right) "
                  f"in {tr['segments']} frames, {tr['collisions']} collisions",
                  f"  DTC min {fmt(d['min'])} / p50 {fmt(d['p50'])} / max {fmt(d['max'])} m; "
                  f"overshoot p50 {fmt(o['p50'], '.2f')} / max {fmt(o['max'], '.2f')} %"]
    hw = r.get("health_worst") or {}
    if len(r.get("health") or []) > 1:
        lines.append(f"per minute ({len(r['health'])}): worst deadline misses {fmt(hw.get('deadline_misses'), 'd')}, "
                     f"period p99 |dev| {fmt(hw.get('period_ms_p99_dev'))} ms, latency p99 {fmt(hw.get('latency_ms_p99'))} ms, "
                     f"solve p99 {fmt(hw.get('solve_ms_p99'))} ms (JSON 'health', plot health.png)")
    cons = (r["control"] or {}).get("constraints")
    if cons:
        over = [f"{k} (max {v['max']:.1f} > {v['limit']:.1f}, {v['samples_over']} samples)" for k, v in cons.items()
                if isinstance(v, dict) and v["samples_over"]]
        lines.append("  constraint violations: " + ("; ".join(over) if over else "none"))
    fr = r.get("friction") or {}
    if fr.get("gg"):
        lines.append(f"  g-g use ({fr['gg_source']}) max {fr['gg']['max']:.2f}, p99 {fr['gg']['p99']:.2f} of mu g")
    if fr.get("kamm"):
        lines.append("  Kamm use max " + ", ".join(f"{w} {v['max']:.2f}" for w, v in fr["kamm"].items()
                                                    if v["max"] is not None))
    for n in r["notes"]:
        lines.append(f"note: {n}")
    for p in r["plots"]:
        lines.append(f"plot: {p}")
    lines.append("KPI definitions: --json prints them under 'definitions'")
    return "\n".join(lines)
