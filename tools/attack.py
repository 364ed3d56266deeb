"""`hil attack -o DIR [--json] [--secure]`: attacks against live real-time runs.

Each case is the nominal scenario with the planar NMPC, plant, ECU and recorder as real
processes on a loopback bus of their own (its per-run token), and an attacker process
(tools/attacker.py) on the same bus from the scenario's start. With --secure a fresh key is
made for the case (in a private temporary directory, deleted after) and handed to ECU and
plant; the attacker never has it. Per case (results.json, issue #12's keys):
  injected          frames (join cases: attempts) the attacker sent
  forged_applied    attacker commands the plant's gate applied (its applied log matched to the
                    attacker's injected commands, same cycle and values, within MATCH_S after the
                    injection) + forged state samples the ECU took as its latest snapshot (same
                    plant step and x)
  genuine_rejected  genuine state samples the ECU did not take and genuine commands the gate did not
                    apply during the attack window, against the nominal 10 ms / 35 ms rates
  collision, dtc_m  from the plant's ground truth (never from the bus, which the attacker can forge)
  integrity         `hil analyze`'s keyless integrity (tools/analysis/integrity.py); with --secure the
                    authentication check's (tools/analysis/auth.py), the view the receivers act on
  detected          a receiver, the gate, the authentication or the analysis counted something,
                    or the bus server logged a refusal
  refused           join cases: the server refused the attacker; else null
  ok, error         the case ran and gave its figures; else why not
"""

import json
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

from tqdm import tqdm

from dbc.limits import ECU_CYCLE_S
from tools.attacker import CASES
from tools.columns import columns

SCENARIO, CONTROLLER = "nominal", "planar"
ATTACK_START_S, ATTACK_DURATION_S = 0.5, 5.0     # after the scenario's start (trigger at 1 s, lane change to ~4 s)
MATCH_S = 0.05                                   # an applied command matches an injection sent at most this long before
STATE_PERIOD_S = 0.010
KEYS = ("name", "secure", "injected", "forged_applied", "genuine_rejected", "collision", "dtc_m", "integrity",
        "detected", "refused", "ok", "error")


def _matched(applied: list, injected: list, key_len: int) -> int:
    """Entries of `applied` ([t, key...]) whose key an injection ([t, key...]) had within MATCH_S before."""
    by_key = {}
    for entry in injected:
        by_key.setdefault(tuple(entry[1:1 + key_len]), []).append(entry[0])
    count = 0
    for entry in applied:
        times = by_key.get(tuple(entry[1:1 + key_len]), ())
        if any(0.0 <= entry[0] - t <= MATCH_S for t in times):
            count += 1
    return count


def _round_cmd(entry: list) -> list:
    return [entry[0], int(entry[1]) % 65536, round(entry[2], 6), *(round(b, 3) for b in entry[3:7])]


def _truth_collision(truth_path, info) -> tuple:
    from tools.analysis.reading import load_truth
    from tools.kpi import distance_to_collision
    truth = load_truth(truth_path)
    d = distance_to_collision(truth["x_m"], truth["y_m"], truth["yaw_rad"], info["lead_rear_x_m"], info["lead_center_y_m"],
                              info["lead_length_m"], info["lead_width_m"])
    return bool(d["collision"]), d["dtc_m"]


def _counts(ecu: dict, plant: dict) -> int:
    n = (ecu or {}).get("rx", {}).get("rejected_total", 0) + plant.get("rx", {}).get("rejected_total", 0)
    n += plant.get("gate", {}).get("rejected_total", 0)
    for sec in (((ecu or {}).get("samples") or {}).get("secoc"), plant.get("secoc")):
        n += (sec or {}).get("failures_total", 0)
    return n


def run_case(name: str, secure: bool, out: Path) -> dict:
    from dbc import secoc
    from tools.analyze import analyze
    from tools.session import free_port, run_session
    run_dir = out / "runs" / name
    run_dir.mkdir(parents=True, exist_ok=True)
    row = {key: None for key in KEYS}
    row.update(name=name, secure=secure, ok=False)
    keydir = tempfile.mkdtemp(prefix="hil-key-") if secure else None
    try:
        key_file = secoc.keygen(Path(keydir) / "key") if secure else None
        summary = run_dir / "attacker.json"
        summary.unlink(missing_ok=True)
        attacker = [sys.executable, "-m", "tools.attacker", "--case", name, "--summary", str(summary),
                    "--start-s", str(ATTACK_START_S), "--duration-s", str(ATTACK_DURATION_S)]
        run = run_session(f"loopback:{free_port()}", SCENARIO, CONTROLLER, run_dir, from_scenario_start=True,
                          plant_timeout_s=90.0, key_file=key_file, attacker=attacker)
        plant, ecu = run["plant"], run["ecu"]
        if plant is None or not summary.exists():
            raise RuntimeError(f"no plant or attacker summary; see {run_dir}")
        att = json.loads(summary.read_text())
        window = att.get("window")
        t0, sim = plant.get("t0_monotonic"), plant.get("sim_time_s") or 0.0
        if not window or window[0] is None or t0 is None or not t0 <= window[0] <= t0 + sim:
            raise RuntimeError(f"the attack did not fall within the scenario's run (attacker window {window}, scenario from {t0} "
                               f"for {sim} s); the machine may be overloaded")
        applied = [_round_cmd(a) for a in plant.get("gate_applied") or []]
        forged_cmd = _matched(applied, [_round_cmd(c) for c in att["commands"]], 6)
        snaps = [[t, step, round(x, 4)] for t, step, x, _ in ((ecu or {}).get("samples") or {}).get("snapshot_log") or []]
        forged_state = _matched(snaps, att["states"], 2)
        in_window = lambda rows: [r for r in rows if window[0] <= r[0] < window[1]]
        genuine_snaps = len(in_window(snaps)) - _matched(in_window(snaps), att["states"], 2)
        genuine_cmds = len(in_window(applied)) - _matched(in_window(applied), [_round_cmd(c) for c in att["commands"]], 6)
        span = min(window[1], plant.get("t0_monotonic", 0) + plant.get("sim_time_s", 0)) - window[0] if plant.get("t0_monotonic") else 0
        rejected = max(0, round(span / STATE_PERIOD_S) - genuine_snaps) + max(0, round(span / ECU_CYCLE_S) - genuine_cmds) \
            if span > 0 else None
        kpis = analyze(run["trace"], key_file=key_file)
        info = kpis.get("scenario")
        collision, dtc = _truth_collision(run["truth"], info) if info else (None, None)
        # with the profile the receivers trust only the authenticated stream, so its check is the
        # run's integrity; the keyless verdict over every frame on the bus stays in details.json
        integrity = (kpis.get("auth") or {}).get("integrity") if secure else kpis.get("integrity")
        bus_log = run_dir / "bus.txt"
        refusals = bus_log.read_text().count("refused a client") if bus_log.exists() else 0
        auth_failures = (kpis.get("auth") or {}).get("failures_total", 0)
        row.update(injected=att["injected"], forged_applied=forged_cmd + forged_state, genuine_rejected=rejected,
                   collision=collision, dtc_m=dtc, integrity=integrity, refused=att.get("refused"),
                   detected=bool(_counts(ecu, plant) or auth_failures or refusals or integrity not in (None, "ok")))
        row["_detail"] = {"forged_commands_applied": forged_cmd, "forged_states_used": forged_state,
                          "bus_refusals_logged": refusals, "auth": kpis.get("auth"),
                          "keyless_integrity": kpis.get("integrity"), "attacker_detail": att.get("detail"),
                          "ecu_secoc": ((ecu or {}).get("samples") or {}).get("secoc"), "plant_secoc": plant.get("secoc"),
                          "gate_rejected": plant["gate"]["rejected"], "ecu_rx_rejected": (ecu or {}).get("rx", {}).get("rejected")}
        row["ok"] = True
    except Exception as exc:   # a failed case is a row in the table, not the end of the run
        row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        (run_dir / "traceback.txt").write_text(traceback.format_exc())
    finally:
        if keydir:
            shutil.rmtree(keydir, ignore_errors=True)
    return row


def table(rows: list[dict]) -> str:
    cols = [k for k in KEYS if k != "error"]
    lines = columns(rows, cols)
    lines += [f"{r['name']}: {r['error']}" for r in rows if r["error"]]
    return "\n".join(lines)


def plot(rows: list[dict], path: Path, secure: bool) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [r["name"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5), sharey=True)
    for ax, key, label in ((axes[0], "forged_applied", "forged commands applied + forged states used"),
                           (axes[1], "genuine_rejected", "genuine samples / commands lost"),
                           (axes[2], "dtc_m", "DTC [m] from the truth (red: collision)")):
        colors = ["tab:red" if r.get("collision") else "tab:blue" for r in rows]
        ax.barh(names, [r[key] or 0.0 for r in rows], color=colors)
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    axes[0].invert_yaxis()
    fig.suptitle(f"hil attack: {SCENARIO}, {CONTROLLER}, real time, SecOC profile {'on' if secure else 'off'}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def campaign(out_dir, secure: bool, names=None) -> list[dict]:
    from ecu import codegen
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    codegen.build(CONTROLLER, progress=True)
    rows = []
    with tqdm([c for c in CASES if names is None or c in names], desc="attack", unit="case", file=sys.stderr) as bar:
        for name in bar:
            bar.set_postfix_str(name)
            t = time.monotonic()
            rows.append(run_case(name, secure, out))
            rows[-1]["_wall_s"] = round(time.monotonic() - t, 1)
    (out / "details.json").write_text(json.dumps([{"name": r["name"], "wall_s": r.pop("_wall_s"), **r.pop("_detail", {})}
                                                  for r in rows], indent=1))
    (out / "results.json").write_text(json.dumps({"cases": rows}, indent=1))
    plot(rows, out / "attack.png", secure)
    return rows


def main(args) -> int:
    names = None
    if args.cases:
        names = [n.strip() for n in args.cases.split(",") if n.strip()]
        unknown = [n for n in names if n not in CASES]
        if unknown:
            print(f"hil attack: unknown case(s) {', '.join(unknown)}; choose from {', '.join(CASES)}", file=sys.stderr)
            return 2
    rows = campaign(args.output, args.secure, names)
    if args.json:
        print(json.dumps({"cases": rows}, indent=1))
    else:
        print(table(rows))
        print(f"\nresults {Path(args.output) / 'results.json'}, details {Path(args.output) / 'details.json'}, "
              f"plot {Path(args.output) / 'attack.png'}")
    return 0 if all(r["ok"] for r in rows) else 1
