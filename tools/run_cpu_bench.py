"""CPU seconds each process of one lockstep campaign run burns (bus server, recorder, ECU, plant,
and the campaign task itself: session plus trace analysis), to see why two runs at once do or
do not fit on two cores. A run is real processes on a real loopback bus, as `hil campaign` runs it.

    python -m tools.run_cpu_bench [--scenario set1_v090] [--controller planar] [--repeat 1] [--no-zygote] [--json]

As on a campaign worker, the run's processes are forked from a zygote (tools.zygote) started
before the measured runs; --no-zygote starts each as a fresh interpreter (the real-time paths do).
Per-process figures are sampled from /proc every SAMPLE_S (so each may be short by up to that
much of its shutdown); `children_total_s` is the exact total of the run's processes (from
RUSAGE_CHILDREN, or as the forked ones report it at exit) and `run_wall_s` the run's wall time;
`cores` = CPU seconds / wall seconds.
"""

import argparse
import json
import resource
import sys
import tempfile
import threading
import time

import psutil

SAMPLE_S = 0.02
ROLES = (("dbc.loopback", "bus_server"), ("record", "recorder"), ("ecu.cli", "ecu"), ("plant.cli", "plant"),
         ("faults", "gateway"))
FORKED_ROLES = {"hil-bus": "bus_server", "hil-recorder": "recorder", "hil-ecu": "ecu", "hil-plant": "plant",
                "hil-tool": "gateway"}      # tools.zygote names its children so


def _role(child) -> str:
    if child.name() in FORKED_ROLES:
        return FORKED_ROLES[child.name()]
    text = " ".join(child.cmdline() or ())
    if "multiprocessing.forkserver" in text:      # forked, not yet named: its command line is the zygote's
        return "other"
    return next((role for needle, role in ROLES if needle in text), "other")


class CpuSampler(threading.Thread):
    """Last seen user+system CPU seconds of every descendant of this process, by pid."""

    def __init__(self):
        super().__init__(daemon=True)
        self.seen = {}              # pid -> [role, cpu_s]
        self.before = {c.pid for c in psutil.Process().children(recursive=True)}   # the zygote, not the run's
        self._done = threading.Event()

    def run(self):
        me = psutil.Process()
        while not self._done.is_set():
            for child in me.children(recursive=True):
                if child.pid in self.before:
                    continue
                try:
                    with child.oneshot():
                        times = child.cpu_times()
                        entry = self.seen.setdefault(child.pid, ["other", 0.0])
                        if entry[0] == "other":        # seen between fork and exec: name it once it has its command line
                            entry[0] = _role(child)
                        entry[1] = max(entry[1], times.user + times.system)
                except psutil.Error:
                    pass
            self._done.wait(SAMPLE_S)

    def stop(self) -> dict:
        self._done.set()
        self.join()
        per_role = {}
        for role, cpu_s in self.seen.values():
            per_role[role] = per_role.get(role, 0.0) + cpu_s
        return per_role


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _self_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_THREAD)     # the task thread, not this sampler
    return r.ru_utime + r.ru_stime


def one_run(scenario: str, controller: str, out_dir) -> dict:
    """One lockstep run as a campaign task runs it (tools.runspec.run_spec), CPU per process."""
    from tools.runspec import make_spec, run_spec
    spec = make_spec(scenario, controller)
    sampler = CpuSampler()
    kids0, self0, t0 = _children_cpu_s(), _self_cpu_s(), time.monotonic()
    sampler.start()
    row = run_spec(spec, out_dir)
    per_role = sampler.stop()
    wall = time.monotonic() - t0
    task = _self_cpu_s() - self0
    children = row["cpu_s"] - task if "cpu_s" in row else _children_cpu_s() - kids0    # run_spec's count: forked ones too
    figures = {role: round(cpu, 2) for role, cpu in sorted(per_role.items())}
    total = children + task
    return {"scenario": scenario, "controller": controller, "ok": row["ok"], "error": row.get("error"),
            "run_wall_s": round(wall, 2), "cpu_s": figures, "children_total_s": round(children, 2),
            "task_s": round(task, 2), "total_cpu_s": round(total, 2), "cores": round(total / wall, 2),
            "kpis": {k: row.get(k) for k in ("collision", "dtc_min_m", "max_lateral_error_m", "ecu_cycles") if k in row}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.run_cpu_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="set1_v090")
    parser.add_argument("--controller", default="planar")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--no-zygote", action="store_true", help="start each process as a fresh interpreter")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        print("run_cpu_bench: --repeat must be at least 1", file=sys.stderr)
        return 2
    from ecu import codegen
    codegen.build(args.controller, progress=True)       # never inside the measured run
    if not args.no_zygote:
        from tools import zygote
        print(zygote.install(), file=sys.stderr)
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-cpu-") as tmp:
        for i in range(args.repeat):
            rows.append(one_run(args.scenario, args.controller, f"{tmp}/run{i}"))
    if args.json:
        print(json.dumps(rows if args.repeat > 1 else rows[0], indent=1))
        return 0
    for r in rows:
        parts = "  ".join(f"{k} {v:.2f}" for k, v in r["cpu_s"].items())
        print(f"{r['scenario']} {r['controller']}: wall {r['run_wall_s']:.2f} s, CPU s: {parts}  task {r['task_s']:.2f}  "
              f"total {r['total_cpu_s']:.2f} ({r['cores']:.2f} cores){'' if r['ok'] else '  FAILED: ' + str(r['error'])}")
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
