"""The integrity of a run, as `hil analyze` reports it: can its KPIs be trusted?

The keyless checks of dbc.integrity, run over the trace by the same receiver and plausibility
filter the ECU uses (tools/analysis/decoding.py): conflicts (same id and counter, other bytes),
counter divergence (a second consistent stream beside the followed one), early frames (before the
followed stream's slot: an intruder, real-time traces) and implausible state jumps. `integrity` is
  ok       none of them;
  suspect  some, each refused: a second sender was on the bus (attacked, or a misconfigured node)
           and the receivers kept to one consistent stream; `contained` is true. The KPIs come
           from that stream and cannot be trusted on their own (check them against ground truth);
  failed   the receivers could not tell the senders apart: a conflict (payload or divergence,
           not early frames, which are refused without doubt) lasted longer than
           dbc.integrity.CONFLICT_FAULT_S (the ECU would have gone to FAULT), or more than
           FAILED_IMPLAUSIBLE_SHARE of the state samples were implausible; `contained` is false.
Other checks (authentication failures of a secure profile) add to `evidence` through `extra`.
"""

from dbc.integrity import CONFLICT_FAULT_S

FAILED_IMPLAUSIBLE_SHARE = 0.01
INTEGRITY_LEVELS = ("ok", "suspect", "failed")


def integrity(decoded, extra: dict | None = None) -> dict:
    """{"integrity", "contained", "kpis_trusted", "evidence": {...}, "note"} from a DecodedTrace."""
    rx = decoded.receiver
    conflicts = rx.get("conflicts") or {}
    payload = sum(v.get("payload", 0) for v in conflicts.values())
    divergence = sum(v.get("divergence", 0) for v in conflicts.values())
    early = int((rx.get("rejected") or {}).get("early", 0))
    plaus = decoded.plausibility or {}
    implausible = int(plaus.get("implausible", 0))
    samples = len(decoded.states) + implausible
    evidence = {"conflicts": payload, "counter_divergence": divergence, "early_frames": early,
                "implausible_jumps": implausible,
                "implausible_by_reason": plaus.get("by_reason", {}), "conflicting_messages": sorted(conflicts),
                "intruded_messages": sorted(rx.get("intruders") or {}),
                "conflict_episodes": decoded.conflict_episodes,
                "conflict_longest_s": round(decoded.conflict_longest_s, 4)}
    for key, value in (extra or {}).items():
        evidence[key] = value
    level = "ok"
    if payload or divergence or early or implausible or any(bool(v) for v in (extra or {}).values()):
        level = "suspect"
    if decoded.conflict_longest_s > CONFLICT_FAULT_S or (samples and implausible > FAILED_IMPLAUSIBLE_SHARE * samples):
        level = "failed"
    note = None
    if level != "ok":
        found = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in evidence.items()
                          if isinstance(v, int) and v and k != "conflict_episodes")
        what = ("detected and contained: every foreign frame was refused and the receivers kept to one consistent "
                "stream" if level == "suspect" else
                "not contained: the receivers could not tell the senders apart for longer than "
                f"{CONFLICT_FAULT_S:.2f} s, or too many samples were implausible")
        note = (f"integrity {level}: {found or 'see evidence'}; a second sender was on the bus or the data were "
                f"tampered with, {what}; the KPIs (collision, DTC, tracking) cannot be trusted without ground truth")
    return {"integrity": level, "contained": None if level == "ok" else level == "suspect", "kpis_trusted": level == "ok", "evidence": evidence,
            "note": note}
