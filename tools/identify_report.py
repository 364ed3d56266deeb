"""`hil identify` output: identify.json, identify.md, PNG plots and the calibration file.

The calibration is written from the paper calibration's text (ecu/config/vehicle_paper.toml)
with the identified values substituted, each with its fit error in the comment, so the two
files stay comparable line by line.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np

from tools.plots import _save as save
from tools.plots import plt


def _sub(text: str, key: str, value: float, comment: str) -> str:
    pat = re.compile(rf"^({re.escape(key)}\s*=\s*)([^#\n]*?)(\s*#.*)?$", re.M)
    if not pat.search(text):
        raise KeyError(f"{key} not in the calibration template")
    return pat.sub(lambda m: f"{m.group(1)}{value:.6g}".ljust(42) + f"# {comment}", text, count=1)


def calibration_text(res: dict) -> str:
    """The identified calibration as TOML text (template: the paper calibration)."""
    from ecu.calibration import CALIBRATIONS
    r = res["result"]
    b = r["bicycle"]
    text = CALIBRATIONS["paper"].read_text()
    head, _, body = text.partition('name = "paper"\n')
    gains = ", ".join(f"{g['speed_kph']:.0f} km/h {g['identified_err_pct']:+.1f} %" for g in r["yaw_gain"])
    header = ("# The ECU's vehicle calibration \"identified\" (the default): written by `hil identify`\n"
              "# (tools/identify.py) from proving-ground manoeuvres on the car (the plant): step steer and\n"
              "# sine sweep at 60/90/120 km/h, ramp steer and braking ramps on mu 0.5/0.7/0.9, a brake step.\n"
              "# Mass, CG, tracks and I_zz are measured statically (unchanged); the values marked\n"
              "# 'identified' are fitted, errors 1 sigma of the fit; `hil identify -o DIR` writes the\n"
              "# report with the residuals and plots (summary: docs/identification.md).\n"
              f"# Steady yaw-rate gain of the fitted model against the car: {gains}.\n"
              "# The paper calibration stays available: HIL_ECU_CALIBRATION=paper (vehicle_paper.toml).\n"
              'name = "identified"\n')
    body = _sub(body, "cornering_stiffness_front_npr", b["cf_axle_npr"] / 2,
                f"identified: per tyre, axle {b['cf_axle_npr'] / 1e3:.1f} +- {b['cf_sigma'] / 1e3:.2f} kN/rad")
    body = _sub(body, "cornering_stiffness_rear_npr", b["cr_axle_npr"] / 2,
                f"identified: per tyre, axle {b['cr_axle_npr'] / 1e3:.1f} +- {b['cr_sigma'] / 1e3:.2f} kN/rad")
    s = r["slip_stiffness"]
    body = _sub(body, "longitudinal_stiffness_n", s["c_kappa_n"],
                f"identified: front tyre F_x / kappa at kappa {s['kappa_mean']:.3f}, +- {s['c_kappa_sigma']:.0f} N")
    for axle in ("front", "rear"):
        f = r[f"brake_{axle}"]
        # the model's first-order lag carries the dead time too: e^(-T_d s)/(1 + T_l s) ~ 1/(1 + (T_d + T_l) s),
        # the same mean delay; with T_l alone the ECU expects its brakes to release 60 ms sooner than they do
        body = _sub(body, f"lag_{axle}_s", round(f["lag_s"] + f["dead_time_s"], 4),
                    f"identified: lag {f['lag_s']:.3f} s + dead time {f['dead_time_s']:.3f} s (the model has one lag)")
    fr = r["friction"]
    lat = ", ".join(f"mu {k}: {v:.3f}" for k, v in sorted(fr["lateral"].items()))
    lon = ", ".join(f"mu {k}: {v:.3f}" for k, v in sorted(fr["longitudinal"].items()))
    body = _sub(body, "usable_lateral", round(r["friction_usable_lateral"], 3), f"identified: min over {lat}")
    body = _sub(body, "usable_longitudinal", round(r["friction_usable_longitudinal"], 3),
                f"identified: min over {lon}")
    body = body.replace("# Usable friction as a fraction of the announced mu g: the paper's constraints assume all of it.",
                        "# Usable friction as a fraction of the announced mu g (ramp steer / braking ramp peaks);\n"
                        "# the ECU's isotropic friction circles take the smaller of the two (Vehicle.friction_scale).")
    return header + body


def _plots(res: dict, out: Path) -> list[str]:
    from ecu.calibration import load_vehicle
    from tools.identify import SPEEDS_KPH, bicycle_response
    logs, r = res["logs"], res["result"]
    veh = load_vehicle(Path(__file__).resolve().parents[1] / "ecu" / "config" / "vehicle_paper.toml")
    b = r["bicycle"]
    theta = (b["cf_axle_npr"], b["cr_axle_npr"], b["izz_kgm2"])
    theta_paper = (2 * veh.c_alpha_front_npr, 2 * veh.c_alpha_rear_npr, veh.yaw_inertia_kgm2)
    files = []
    fig, axes = plt.subplots(2, len(SPEEDS_KPH), figsize=(13, 6), squeeze=False)
    for j, kph in enumerate(SPEEDS_KPH):
        for i, kind in enumerate(("step", "sweep")):
            log = logs[f"{kind}_{kph:.0f}"]
            ax = axes[i, j]
            ax.plot(log["t"], log["r"], label="car (plant)", lw=1.5)
            ax.plot(log["t"], bicycle_response(theta, log, veh)[0], "--", label="identified model")
            ax.plot(log["t"], bicycle_response(theta_paper, log, veh)[0], ":", label="paper calibration")
            ax.set_title(f"{kind} steer, {kph:.0f} km/h")
            ax.set_xlabel("t [s]")
            ax.set_ylabel("yaw rate [rad/s]")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    files.append(save(fig, out / "identify_linear.png"))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    L = veh.lf_m + veh.lr_m
    for name, log in logs.items():
        if name.startswith("ramp_"):
            v = np.maximum(log["vx"], 1.0)
            ok = np.abs(log["r"]) > 1e-3
            kin = L * log["r"][ok] / v[ok]                    # Ackermann angle L / R
            a1.plot(log["ay"][ok] / 9.81, np.degrees(log["delta"][ok] - kin), label=f"mu {log['mu']}")
        if name.startswith("brake_ramp_"):
            a2.plot(log["t"], -log["ax"] / (log["mu"] * 9.81), label=f"mu {log['mu']}")
    a1.set_xlabel("a_y [g]")
    a1.set_ylabel("delta - L/R [deg] (understeer)")
    a1.set_title("ramp steer 90 km/h (slope: understeer gradient)")
    a2.set_xlabel("t [s]")
    a2.set_ylabel("deceleration / (mu g)")
    a2.set_title("braking ramp 90 km/h")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    files.append(save(fig, out / "identify_limits.png"))
    return files


def write_report(res: dict, out: Path) -> Path:
    """identify.json, identify.md, the plots and vehicle_identified.toml into `out`; returns the toml."""
    r = res["result"]
    (out / "identify.json").write_text(json.dumps(r, indent=1, default=float))
    cal = out / "vehicle_identified.toml"
    cal.write_text(calibration_text(res))
    plots = _plots(res, out)
    b, bf = r["bicycle"], r["bicycle_free_izz"]
    lines = ["# hil identify: the ECU's vehicle model from the car", "",
             "| parameter | identified | 1 sigma | paper calibration |", "|---|---|---|---|",
             f"| C_f axle [kN/rad] | {b['cf_axle_npr'] / 1e3:.1f} | {b['cf_sigma'] / 1e3:.2f} | 120.0 |",
             f"| C_r axle [kN/rad] | {b['cr_axle_npr'] / 1e3:.1f} | {b['cr_sigma'] / 1e3:.2f} | 140.0 |",
             f"| C_kappa [kN] | {r['slip_stiffness']['c_kappa_n'] / 1e3:.1f} | {r['slip_stiffness']['c_kappa_sigma'] / 1e3:.3f} | 100.0 |",
             f"| brake lag front / rear [s] | {r['brake_front']['lag_s']:.3f} / {r['brake_rear']['lag_s']:.3f} | "
             f"dead time {r['brake_front']['dead_time_s']:.3f} / {r['brake_rear']['dead_time_s']:.3f} s (the calibration's "
             "one lag is their sum) | 0.120 / 0.050 |",
             f"| usable lateral friction [mu g] | {r['friction_usable_lateral']:.3f} | per mu: "
             + ", ".join(f"{k}: {v:.3f}" for k, v in sorted(r["friction"]["lateral"].items())) + " | 1.0 |",
             f"| usable longitudinal friction [mu g] | {r['friction_usable_longitudinal']:.3f} | per mu: "
             + ", ".join(f"{k}: {v:.3f}" for k, v in sorted(r["friction"]["longitudinal"].items())) + " | 1.0 |",
             "| usable lateral friction over speed, mu 0.9 [mu g] | " + ", ".join(
                 f"{k} km/h: {v:.3f}" for k, v in sorted(r["friction"]["lateral_by_speed"].items()))
             + " | calibration uses the 90 km/h ramps | - |",
             "", f"Fit residual (RMS of the normalised residuals, yaw rate and a_y): {b['residual_rms']:.3f}. "
             "The 1-sigma errors come from the Jacobian; the data are noise-free, so the residual (model "
             "structure: the car's tyre lag and load transfer the bicycle lacks) is the honest error:", "",
             "| run | yaw rate RMS error [%] | a_y RMS error [%] |", "|---|---|---|"]
    lines += [f"| {n} | {v['r_rms_err_pct']:.1f} | {v['ay_rms_err_pct']:.1f} |" for n, v in b["per_run"].items()]
    lines += ["", "Steady yaw-rate gain r/delta (step steer, t >= 3.5 s):", "",
              "| speed [km/h] | car [1/s] | identified [1/s] | error | paper calibration | error |", "|---|---|---|---|---|---|"]
    lines += [f"| {g['speed_kph']:.0f} | {g['plant']:.3f} | {g['identified']:.3f} | {g['identified_err_pct']:+.1f} % | "
              f"{g['calibration_before']:.3f} | {g['before_err_pct']:+.1f} % |" for g in r["yaw_gain"]]
    lines += ["", f"Diagnostic: with I_zz fitted too, C_f {bf['cf_axle_npr'] / 1e3:.1f}, C_r {bf['cr_axle_npr'] / 1e3:.1f} kN/rad, "
              f"I_zz {bf['izz_kgm2']:.0f} kg m^2 (measured 2400): a free I_zz absorbs the tyre relaxation lag, so the "
              "calibration keeps the measured one.", ""]
    lines += [f"![{Path(p).stem}]({Path(p).name})" for p in plots]
    (out / "identify.md").write_text("\n".join(lines) + "\n")
    return cal


def install_calibration(cal: Path) -> Path:
    """Copy an identified calibration over the ECU's default (ecu/config/vehicle.toml)."""
    from ecu.calibration import CALIBRATIONS
    dst = CALIBRATIONS["identified"]
    shutil.copyfile(cal, dst)
    return dst


__all__ = ["calibration_text", "write_report", "install_calibration"]
