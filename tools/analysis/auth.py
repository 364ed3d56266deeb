"""Authentication of a recorded run (SecOC profile, dbc/secoc.py), for `hil analyze --key-file`.

Every frame of the trace goes through the same verifying filter the ECU and the plant use
(all authenticated groups). The result counts verified samples and authentication failures
by kind, and the genuine samples that never verified (gaps in each group's freshness), and
judges the authenticated stream:
  ok       every authenticated group verified, no gap while failures were seen (attacks, if
           any, were refused without costing a genuine sample)
  suspect  authentication failures and verified samples missing (the attack cost genuine ones)
  failed   a group whose messages are in the trace never verified (wrong key, or all forged)
"""

from dbc.secoc import SecureInput


def auth_check(frames, contract, key: bytes) -> dict:
    secure = SecureInput(key, contract=contract)
    present = set()
    member_ids = {contract.spec(n).frame_id: a for a, names in secure.groups.items() for n in names}
    for frame in frames:
        auth = member_ids.get(frame.arbitration_id)
        if auth is not None:
            present.add(auth)
        secure.feed(frame)
    stats = secure.stats()
    never = sorted(a for a in present if not secure.verified.get(a))
    gaps = sum(stats["freshness_gaps"].values())
    if never:
        integrity = "failed"
    elif stats["failures_total"] and gaps:
        integrity = "suspect"
    else:
        integrity = "ok"
    return {**stats, "never_verified": never, "integrity": integrity}
