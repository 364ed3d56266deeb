"""`plant`: the vehicle simulator."""

import argparse
import json
import sys

from dbc.bus import BUS_GIVE_UP_S
from dbc.cli_policy import add_bus_argument, add_debug_argument, add_key_argument, dispatch

DESCRIPTION = """Vehicle plant simulator (double-track, Magic Formula tyres, hydraulic brakes).

  run        simulate a scenario as a process on the bus (real time or lockstep with the ECU)
  scenarios  list the scenario files (the paper's sets 1-4, pre-braking, nominal)
  bench      lockstep speed of the model on one core: prints realtime_factor
"""


def build_parser():
    parser = argparse.ArgumentParser(prog="plant", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_argument(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("run", help="run a scenario on the bus")
    p.set_defaults(func=_run)
    add_bus_argument(p)
    p.add_argument("--scenario", default="nominal", help="scenario name (`plant scenarios`) or a .toml file")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--realtime", action="store_true", help="integrate against the wall clock (default)")
    mode.add_argument("--lockstep", action="store_true", help="advance one ECU cycle per valid command")
    p.add_argument("--truth", default=None, metavar="FILE", help="write ground truth at full rate to this CSV")
    p.add_argument("--summary", default=None, metavar="FILE", help="also write the stop summary JSON here")
    add_key_argument(p)
    p.add_argument("--bus-give-up-s", type=float, default=BUS_GIVE_UP_S, metavar="S",
                   help="a failed bus is reopened with backoff for S seconds, then the plant stops (summary, rc 1)")
    p.add_argument("--params", default=None, metavar="FILE", help="vehicle parameter file (default: plant/params/sedan.toml)")
    p.add_argument("--wait-for-ecu", type=float, default=30.0, metavar="S",
                   help="real time: hold the initial state until ECU status frames appear, at most S seconds")
    p.add_argument("--noise", action="store_true", help="add sensor noise and bias to the published states")
    p.add_argument("--seed", type=int, default=None, help="noise seed")
    p.add_argument("--time-dilation", type=float, default=1.0, metavar="F",
                   help="real time slowed by F (wall s per simulated s), for emulated machines; the ECU needs the same F")
    p.add_argument("--silence-at", type=float, default=None, metavar="S", help="test hook: stop publishing at sim time S")
    p.add_argument("--silence-for", type=float, default=0.0, metavar="S", help="test hook: ... for S seconds")

    sub.add_parser("scenarios", help="list the scenarios").set_defaults(func=_scenarios)

    p = sub.add_parser("bench", help="model speed in lockstep on one core")
    p.set_defaults(func=_bench)
    p.add_argument("--scenario", default="nominal", help="scenario name (`plant scenarios`) or a .toml file")
    p.add_argument("--json", action="store_true")
    return parser


def _run(args) -> int:
    import sys

    from dbc.cli_policy import configure_security
    from plant import process
    if configure_security(args):          # off (the default) says nothing
        print("plant: SecOC profile on", file=sys.stderr, flush=True)
    return process.main(args)


def _scenarios(args) -> int:
    from plant.scenario import list_scenarios, load_scenario
    print(f"{'name':<14}{'set':>4}{'km/h':>7}{'mu':>6}{'wind km/h':>10}{'C2':>6}{'pre-brake m/s^2':>16}  description")
    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:<14}{sc.set_id:>4}{sc.speed_set_mps * 3.6:>7.0f}{sc.mu:>6.2f}{sc.wind_speed_mps * 3.6:>10.0f}"
              f"{sc.c2_mps2:>6.1f}{sc.prebrake_decel_mps2:>16.2f}  {sc.description}")
    return 0


def _bench(args) -> int:
    from plant.bench import run_bench
    result = run_bench(args.scenario)
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0


def main(argv=None) -> int:
    from dbc.bus import BusSpecError
    from dbc.secoc import KeyFileError
    from plant.params import ParamsError
    from plant.scenario import ScenarioError
    return dispatch("plant", build_parser(), argv, (BusSpecError, ScenarioError, ParamsError, KeyFileError, OSError))


if __name__ == "__main__":
    sys.exit(main())
