"""`hil dbc-report`: what the DBC defines and what its periodic traffic costs on the bus."""

import json

from dbc.bus import BITRATE
from dbc.codec import load_contract
from dbc.messages import COMMAND_COPIES, COMMAND_MESSAGES


def frame_bits_worst_case(data_bytes: int, extended_id: bool = False) -> int:
    """Bits on the wire of one classic CAN data frame with worst-case bit stuffing
    (SOF..CRC is stuffed: one stuff bit per 4 bits after the first; Davis et al. 2007)."""
    stuffed_region = (54 if extended_id else 34) + 8 * data_bytes
    unstuffed_tail = 13  # CRC delimiter, ACK slot + delimiter, EOF (7), intermission (3)
    return stuffed_region + unstuffed_tail + (stuffed_region - 1) // 4


def report(dbc_path=None, bitrate: int = BITRATE) -> dict:
    from dbc.secoc import groups
    contract = load_contract(str(dbc_path) if dbc_path else None)
    authenticators = set(groups(contract))        # sent only with the SecOC profile on
    messages, total, secoc_load = [], 0.0, 0.0
    for spec in sorted(contract.specs.values(), key=lambda s: s.frame_id):
        bits = frame_bits_worst_case(spec.length)
        copies = COMMAND_COPIES if spec.name in COMMAND_MESSAGES else 1     # commands go out twice (docs/can-contract.md §3.3)
        load = 100.0 * copies * bits / spec.cycle_time_s / bitrate if spec.cycle_time_s else 0.0
        total += load
        if spec.name in authenticators:
            secoc_load += load
        messages.append({"secoc_authenticator": spec.name in authenticators, "name": spec.name, "id": f"0x{spec.frame_id:03X}", "dlc": spec.length,
                         "senders": list(spec.senders), "cycle_time_ms": spec.cycle_time_s * 1000 if spec.cycle_time_s else None,
                         "e2e_data_id": spec.data_id, "frame_bits_worst_case": bits, "copies_per_cycle": copies, "bus_load_pct": round(load, 3),
                         "signals": len(spec.db_message.signals)})
    unprotected = [m["name"] for m in messages if m["cycle_time_ms"] and m["e2e_data_id"] is None]
    return {"dbc": str(contract.path.name), "bitrate": bitrate, "messages": messages,
            "bus_load_pct": round(total, 2), "bus_load_pct_profile_off": round(total - secoc_load, 2),
            "bus_load_pct_secoc": round(secoc_load, 2), "unprotected": unprotected}


def main(args) -> int:
    result = report(args.dbc)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{result['dbc']} at {result['bitrate'] // 1000} kbit/s (worst-case stuffing)")
    print(f"{'message':<16}{'id':>7}{'sender':>8}{'cycle ms':>10}{'data id':>9}{'load %':>9}")
    for m in result["messages"]:
        print(f"{m['name']:<16}{m['id']:>7}{','.join(m['senders']):>8}{m['cycle_time_ms'] or '-':>10}"
              f"{m['e2e_data_id'] if m['e2e_data_id'] is not None else '-':>9}{m['bus_load_pct']:>9.2f}")
    print(f"total periodic bus load {result['bus_load_pct']:.2f} % with the SecOC profile on "
          f"({result['bus_load_pct_profile_off']:.2f} % off, authenticators {result['bus_load_pct_secoc']:.2f} %); "
          f"unprotected periodic messages: {result['unprotected'] or 'none'}")
    return 0
