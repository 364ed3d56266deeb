"""The integrity of a run, as `hil analyze` reports it: can its KPIs be trusted?

The keyless checks of dbc.integrity, run over the trace by the same receiver and plausibility
filter the ECU uses (tools/analysis/decoding.py): conflicts (same id and counter, other bytes),
counter divergence (a second consistent stream beside the followed one), early frames (before the
followed stream's slot: an intruder, real-time traces) and implausible state jumps. `integrity` is
  ok       none of them;
  suspect  some, each refused: a second sender was on the bus (attacked, or a misconfigured node)
           and the receivers kept to one consistent stream; `contained` is true. The KPIs come
           from that stream and cannot be trusted on their own (check them against ground truth);
  failed   the receivers could not tell the senders apart for longer than
           dbc.integrity.CONFLICT_FAULT_S: a conflict on the VEH_* state that plausibility did not
           tell apart (dbc.integrity.ConflictJudge: the ECU would have gone to FAULT), or two
           different commands with one counter (payload conflicts on the command frames: the gate
           follows the first, which may be the forger's); or, with no second sender in evidence,
           more than FAILED_IMPLAUSIBLE_SHARE of the state samples were implausible (the state
           itself was tampered with); or no usable state sample came for longer than that under
           the attack (the genuine stream was lost: the ECU went to FAULT). `contained` is false. Early frames and counter divergence
           alone are refused without doubt (the followed stream stays): contained.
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
                "conflict_longest_s": round(decoded.conflict_longest_s, 4),
                "state_conflict_not_told_apart_s": round(decoded.state_conflict_unresolved_s, 4),
                "command_payload_conflict_s": round(decoded.command_payload_conflict_s, 4),
                "state_lost_under_attack_s": round(decoded.state_lost_contested_s, 4)}
    for key, value in (extra or {}).items():
        evidence[key] = value
    level = "ok"
    if payload or divergence or early or implausible or any(bool(v) for v in (extra or {}).values()):
        level = "suspect"
    second_sender = bool(payload or divergence or early)
    if (decoded.state_conflict_unresolved_s > CONFLICT_FAULT_S or decoded.command_payload_conflict_s > CONFLICT_FAULT_S
            or decoded.state_lost_contested_s > CONFLICT_FAULT_S
            or (not second_sender and samples and implausible > FAILED_IMPLAUSIBLE_SHARE * samples)):
        level = "failed"
    note = None
    if level != "ok":
        found = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in evidence.items()
                          if isinstance(v, int) and v and k != "conflict_episodes")
        what = ("detected and contained: every foreign frame was refused and the receivers kept to one consistent "
                "stream" if level == "suspect" else
                "not contained: the receivers could not tell the senders apart for longer than "
                f"{CONFLICT_FAULT_S:.2f} s, or the state itself jumped")
        note = (f"integrity {level}: {found or 'see evidence'}; a second sender was on the bus or the data were "
                f"tampered with, {what}; the KPIs (collision, DTC, tracking) cannot be trusted without ground truth")
    return {"integrity": level, "contained": None if level == "ok" else level == "suspect", "kpis_trusted": level == "ok", "evidence": evidence,
            "note": note}
