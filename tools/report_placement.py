"""Where a campaign run belongs in the report: its set and its scenario parameters, from the
ScenarioInfo fields it carries, or from its scenario name when they are missing (a run that
failed before its trace existed): set1_v090, set2_mu08, set3_w30, set4_c2_05, prebrake, nominal."""

import re

SET_NAMES = {1: "1", 2: "2", 3: "3", 4: "4", 5: "prebrake"}


def controller_of(run: dict) -> str:
    return str(run.get("controller") or "?").strip().lower()


def scenario_name(run: dict) -> str:
    sc = run.get("scenario")
    if isinstance(sc, str):
        return sc
    return str(run.get("scenario_name") or run.get("name") or (sc or {}).get("scenario_id", "?"))


def _scenario_info(run: dict) -> dict | None:
    for key in ("scenario", "scenario_info", "info"):
        v = run.get(key)
        if isinstance(v, dict) and "set_id" in v:
            return v
    return None


def _num(text: str) -> float:
    """Name digits: '075' -> 75, '05' -> 0.5 for mu/C2 style, '0.5' -> 0.5."""
    return float(text)


def placement(run: dict) -> dict:
    """{set, speed_kmh, mu, wind_kmh, c2} of a run (None where unknown)."""
    p = {"set": None, "speed_kmh": None, "mu": None, "wind_kmh": None, "c2": None}
    info = _scenario_info(run)
    if info:
        sid = int(info.get("set_id") or 0)
        p["set"] = SET_NAMES.get(sid, "other")
        if info.get("speed_set_mps") is not None:
            p["speed_kmh"] = round(float(info["speed_set_mps"]) * 3.6, 1)
        if info.get("mu_nominal") is not None:
            p["mu"] = round(float(info["mu_nominal"]), 3)
        if info.get("wind_speed_mps") is not None:
            p["wind_kmh"] = round(float(info["wind_speed_mps"]) * 3.6, 1)
        if info.get("c2_mps2") is not None:
            p["c2"] = round(float(info["c2_mps2"]), 3)
        if p["set"] == "other" and scenario_name(run).lower().startswith("nominal"):
            p["set"] = "nominal"
        return p
    name = scenario_name(run).lower()
    raw_set = str(run.get("set") or "").lower().replace("set", "").strip()
    if m := re.match(r"set1_v(\d+(?:\.\d+)?)", name):
        p.update(set="1", speed_kmh=_num(m.group(1)), mu=0.9)
    elif m := re.match(r"set2_mu(\d+(?:\.\d+)?)", name):
        g = m.group(1)
        p.update(set="2", mu=float(g) if "." in g else int(g) / 10.0, speed_kmh=80.0)
    elif m := re.match(r"set3_w(\d+(?:\.\d+)?)", name):
        p.update(set="3", wind_kmh=_num(m.group(1)), speed_kmh=90.0, mu=0.9)
    elif m := re.match(r"set4_c2_?(\d+(?:\.\d+)?)", name):
        g = m.group(1)
        p.update(set="4", c2=float(g) if "." in g else int(g) / 10.0, speed_kmh=90.0, mu=0.9)
    elif "prebrake" in name or raw_set == "prebrake" or raw_set == "5":
        p.update(set="prebrake", speed_kmh=90.0, mu=0.9)
    elif name.startswith("nominal"):
        p.update(set="nominal", speed_kmh=90.0, mu=0.9, wind_kmh=0.0, c2=5.0)
    elif raw_set in ("1", "2", "3", "4"):
        p["set"] = raw_set
    return p


def close_to(a, b, tol=1e-3):
    return a is not None and b is not None and abs(float(a) - float(b)) <= tol


def is_ok(run: dict) -> bool:
    return bool(run.get("ok", "error" not in run))


def pick_run(runs, controller, pred):
    """Last matching run (ok ones win over failed ones)."""
    match = [r for r in runs if controller_of(r) == controller and pred(placement(r))]
    ok = [r for r in match if is_ok(r)]
    return (ok or match or [None])[-1]
