"""`hil faults`: a CAN gateway between an ECU-side and a plant-side bus that injects faults.

Every frame from one side is forwarded to the other through the rules whose message glob
matches its DBC name (unknown ids are named 0x123). SPEC is one short string of items
KIND=GLOB:ARG, comma-separated, or a TOML file with one table per kind ({GLOB = ARG}):

    drop=VEH_*:0.10          drop each frame with probability 0.10
    burst=VEH_*:10@1s        every 1 s drop the next 10 frames of each matching message
    delay=ECU_*:5ms±2ms      fixed delay plus uniform jitter (5ms+-2ms the same; 5ms~2ms: normal, sigma 2 ms)
    dup=VEH_POSE:0.01        send a frame twice with probability 0.01
    reorder=VEH_*:0.01       hold a frame back behind the next one of its direction
    flip=*:1e-4              flip each bit of the payload with probability 1e-4
    silent=VEH_*:2s+0.3s     drop every matching frame from 2 s for 0.3 s
    seed=7                   (optional) the random seed

Time 0 of bursts and silent windows is the instant both sides have carried a frame (the
plant starts its scenario when it sees the ECU's status). Every direction draws from its
own generator seeded from the seed, so the same frame sequence gets the same faults. The
gateway counts what it did per kind and per message. It stands in for bus hardware, so it
runs at the loopback server's SCHED_FIFO priority where permitted.
"""

import fnmatch
import heapq
import json
import re
import sys
import threading
import time
import tomllib
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

KINDS = ("drop", "burst", "delay", "dup", "reorder", "flip", "silent")
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


class FaultSpecError(ValueError):
    """A fault spec that cannot be understood; the message says which item and what to write."""


@dataclass(frozen=True)
class Rule:
    kind: str
    glob: str
    rate: float = 0.0               # drop, dup, reorder, flip (per bit)
    count: int = 0                  # burst: frames per message
    every_s: float = 0.0            # burst period
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter: str = "uniform"         # uniform | normal
    start_s: float = 0.0            # silent window
    length_s: float = 0.0

    def matches(self, name: str) -> bool:
        return fnmatch.fnmatchcase(name, self.glob)


def _seconds(text: str, item: str) -> float:
    m = re.fullmatch(r"\s*([0-9.eE+-]+)\s*(s|ms|us)\s*", text)
    if not m:
        raise FaultSpecError(f"bad time {text!r} in fault item {item!r}; write e.g. 5ms, 0.3s or 250us")
    return float(m.group(1)) * _UNITS[m.group(2)]


def _probability(text: str, item: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise FaultSpecError(f"bad probability {text!r} in fault item {item!r}; write a number in [0, 1], e.g. 0.10") from None
    if not 0.0 <= p <= 1.0:
        raise FaultSpecError(f"probability {p} in fault item {item!r} is outside [0, 1]")
    return p


def parse_rule(kind: str, glob: str, arg: str) -> Rule:
    item = f"{kind}={glob}:{arg}"
    if kind not in KINDS:
        raise FaultSpecError(f"unknown fault kind {kind!r} in {item!r}; use one of {', '.join(KINDS)}")
    if not glob:
        raise FaultSpecError(f"fault item {item!r} has no message glob; write e.g. {kind}=VEH_*:...")
    if kind in ("drop", "dup", "reorder", "flip"):
        return Rule(kind, glob, rate=_probability(arg, item))
    if kind == "burst":
        m = re.fullmatch(r"\s*(\d+)\s*@\s*(.+)", arg)
        if not m or int(m.group(1)) < 1:
            raise FaultSpecError(f"bad burst {arg!r} in {item!r}; write N@PERIOD, e.g. burst=VEH_*:10@1s")
        return Rule(kind, glob, count=int(m.group(1)), every_s=_seconds(m.group(2), item))
    if kind == "delay":
        m = re.fullmatch(r"(.+?)(?:(±|\+-|~)(.+))?", arg.strip())
        delay = _seconds(m.group(1), item)
        jitter = _seconds(m.group(3), item) if m.group(2) else 0.0
        return Rule(kind, glob, delay_s=delay, jitter_s=jitter, jitter="normal" if m.group(2) == "~" else "uniform")
    m = re.fullmatch(r"(.+?)\+(.+)", arg.strip())        # silent
    if not m:
        raise FaultSpecError(f"bad window {arg!r} in {item!r}; write START+LENGTH, e.g. silent=VEH_*:2s+0.3s")
    return Rule(kind, glob, start_s=_seconds(m.group(1), item), length_s=_seconds(m.group(2), item))


def parse_spec(spec: str | None) -> tuple[list[Rule], int | None]:
    """(rules, seed) from a spec string or a .toml file path; '' or None is no fault at all."""
    if not spec or not spec.strip():
        return [], None
    spec = spec.strip()
    if spec.endswith(".toml"):
        path = Path(spec)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise FaultSpecError(f"cannot read fault file {spec}: {exc}; give a TOML file with one table per kind") from None
        seed = data.pop("seed", None)
        rules = []
        for kind, table in data.items():
            if not isinstance(table, dict):
                raise FaultSpecError(f"{spec}: [{kind}] must be a table of GLOB = ARG, e.g. [drop] \"VEH_*\" = 0.1")
            rules += [parse_rule(kind, glob, str(arg)) for glob, arg in table.items()]
        return rules, seed
    rules, seed = [], None
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        kind, eq, rest = item.partition("=")
        if not eq:
            raise FaultSpecError(f"fault item {item!r} needs KIND=GLOB:ARG, e.g. drop=VEH_*:0.10")
        if kind.strip() == "seed":
            try:
                seed = int(rest)
            except ValueError:
                raise FaultSpecError(f"bad seed {rest!r}; write seed=INTEGER") from None
            continue
        glob, colon, arg = rest.partition(":")
        if not colon:
            raise FaultSpecError(f"fault item {item!r} needs KIND=GLOB:ARG, e.g. drop=VEH_*:0.10")
        rules.append(parse_rule(kind.strip(), glob.strip(), arg.strip()))
    return rules, seed


class _Direction:
    """One way through the gateway: its rules' state and its own random generator."""

    def __init__(self, name: str, target, rng: np.random.Generator):
        self.name, self.target, self.rng = name, target, rng
        self.held = None                 # a frame held back by reorder
        self.burst_left = {}             # (rule index, message) -> frames still to drop in this burst
        self.burst_round = {}            # (rule index, message) -> last burst number started


class FaultGateway:
    """Forwards frames between `ecu_bus` and `plant_bus` through `rules`; `stats()` counts."""

    def __init__(self, ecu_bus, plant_bus, rules, seed: int | None = None, contract=None, clock=time.monotonic):
        from dbc.codec import load_contract
        contract = contract or load_contract()
        self.names = {spec.frame_id: spec.name for spec in contract.specs.values()}
        self.rules = list(rules)
        self.clock = clock
        self.seed = seed
        streams = np.random.SeedSequence(seed).spawn(2)
        self.to_plant = _Direction("ecu->plant", plant_bus, np.random.default_rng(streams[0]))
        self.to_ecu = _Direction("plant->ecu", ecu_bus, np.random.default_rng(streams[1]))
        self.buses = (ecu_bus, plant_bus)
        self.counts = defaultdict(Counter)        # kind -> message -> frames
        self.forwarded = Counter()
        self.send_errors = 0
        self.t0 = None                             # monotonic time 0 of the windows
        self._seen = set()
        self._lock = threading.Lock()
        self._queue = []                           # (due, seq, direction, frame) of delayed frames
        self._seq = 0
        self._wake = threading.Condition()
        self._stop = False
        self._notifiers = []
        self._sender = threading.Thread(target=self._send_delayed, name="faults-delay", daemon=True)

    # --- plumbing --------------------------------------------------------------------------
    def start(self):
        self._sender.start()
        ecu_bus, plant_bus = self.buses
        self._notifiers = [can.Notifier(ecu_bus, [lambda m: self._on_frame(self.to_plant, m)], timeout=0.1),
                           can.Notifier(plant_bus, [lambda m: self._on_frame(self.to_ecu, m)], timeout=0.1)]

    def stop(self):
        for notifier in self._notifiers:
            notifier.stop(1.0)
        with self._wake:
            self._stop = True
            self._wake.notify()
        self._sender.join(1.0)

    def _send(self, direction: _Direction, frame: can.Message):
        try:
            direction.target.send(frame)
            self.forwarded[direction.name] += 1
        except Exception:
            self.send_errors += 1

    def _send_delayed(self):
        with self._wake:
            while not self._stop:
                if not self._queue:
                    self._wake.wait(0.1)
                    continue
                wait = self._queue[0][0] - self.clock()
                if wait > 0:
                    self._wake.wait(wait)
                    continue
                _, _, direction, frame = heapq.heappop(self._queue)
                self._send(direction, frame)

    # --- the faults ------------------------------------------------------------------------
    def _count(self, kind: str, name: str):
        self.counts[kind][name] += 1

    def _on_frame(self, direction: _Direction, msg: can.Message):
        now = self.clock()
        with self._lock:
            if self.t0 is None:
                self._seen.add(direction.name)
                if len(self._seen) == 2:
                    self.t0 = now
            out = self._apply(direction, msg, now)
        for due, frame in out:
            if due is None:
                self._send(direction, frame)
            else:
                with self._wake:
                    heapq.heappush(self._queue, (due, self._seq, direction, frame))
                    self._seq += 1
                    self._wake.notify()

    def _apply(self, d: _Direction, msg: can.Message, now: float) -> list:
        """The frames to send for `msg`: [(due time or None for now, frame)]."""
        name = self.names.get(msg.arbitration_id, f"0x{msg.arbitration_id:X}")
        t = now - self.t0 if self.t0 is not None else None
        data = bytearray(msg.data)
        copies, delay = 1, 0.0
        for i, rule in enumerate(self.rules):
            if not rule.matches(name):
                continue
            kind = rule.kind
            if kind == "silent":
                if t is not None and rule.start_s <= t < rule.start_s + rule.length_s:
                    self._count(kind, name)
                    return []
            elif kind == "burst":
                key = (i, name)
                if t is not None:
                    number = int(t // rule.every_s)
                    if number >= 1 and d.burst_round.get(key) != number:
                        d.burst_round[key] = number
                        d.burst_left[key] = rule.count
                if d.burst_left.get(key, 0) > 0:
                    d.burst_left[key] -= 1
                    self._count(kind, name)
                    return []
            elif kind == "drop":
                if d.rng.random() < rule.rate:
                    self._count(kind, name)
                    return []
            elif kind == "flip":
                flips = d.rng.binomial(8 * len(data), rule.rate) if data else 0
                if flips:
                    for bit in d.rng.choice(8 * len(data), size=flips, replace=False):
                        data[bit // 8] ^= 1 << (bit % 8)
                    self._count(kind, name)
            elif kind == "dup":
                if d.rng.random() < rule.rate:
                    copies = 2
                    self._count(kind, name)
            elif kind == "delay":
                jitter = (d.rng.uniform(-rule.jitter_s, rule.jitter_s) if rule.jitter == "uniform"
                          else d.rng.normal(0.0, rule.jitter_s)) if rule.jitter_s else 0.0
                delay += max(0.0, rule.delay_s + jitter)
                self._count(kind, name)
            elif kind == "reorder":
                if d.held is None and d.rng.random() < rule.rate:
                    d.held = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=msg.is_extended_id)
                    self._count(kind, name)
                    return []
        frame = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=msg.is_extended_id,
                            is_remote_frame=msg.is_remote_frame, dlc=msg.dlc)
        due = now + delay if delay > 0 else None
        out = [(due, frame)] * copies
        if d.held is not None and not (out and out[0][1] is d.held):
            held, d.held = d.held, None
            out.append((due, held))                    # the held frame goes out after this one
        return out

    def stats(self) -> dict:
        per_kind = {kind: dict(sorted(c.items())) for kind, c in sorted(self.counts.items())}
        return {"seed": self.seed, "rules": [r.__dict__ for r in self.rules], "t0_monotonic": self.t0,
                "forwarded": dict(self.forwarded), "faults": per_kind,
                "faults_total": {kind: sum(c.values()) for kind, c in per_kind.items()}, "send_errors": self.send_errors}


def main(args) -> int:
    from dbc.bus import BusSpecError, ResilientBus
    from dbc.process import emit_summary, stop_on_signals
    from dbc.realtime import RT_PRIORITY_BUS, set_fifo
    try:
        rules, seed = parse_spec(args.spec)
    except FaultSpecError as exc:
        print(f"hil faults: {exc}", file=sys.stderr)
        return 2
    seed = args.seed if args.seed is not None else (seed if seed is not None else 0)
    try:
        ecu_bus = ResilientBus(args.ecu_bus, who="faults (ECU side)")
        plant_bus = ResilientBus(args.plant_bus, who="faults (plant side)")
    except BusSpecError as exc:
        print(f"hil faults: {exc}", file=sys.stderr)
        return 2

    class Stop:
        stop_requested = False
    stop = Stop()
    stop_on_signals(stop)
    gateway = FaultGateway(ecu_bus, plant_bus, rules, seed)
    sched = set_fifo(RT_PRIORITY_BUS)
    gateway.start()
    kinds = ", ".join(f"{r.kind} {r.glob}" for r in rules) or "no faults"
    print(f"hil faults: forwarding {args.ecu_bus} <-> {args.plant_bus}: {kinds}, seed {seed} ({sched})",
          file=sys.stderr, flush=True)
    deadline = time.monotonic() + args.duration if args.duration else None
    while not stop.stop_requested and (deadline is None or time.monotonic() < deadline):
        time.sleep(0.05)
    gateway.stop()
    for bus in (ecu_bus, plant_bus):
        bus.shutdown()
    summary = gateway.stats()
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(summary, indent=1))
    emit_summary(summary)
    return 0
