"""`hil`: the user tools around ECU and plant. One module per subcommand in tools/commands/."""

import argparse
import sys

from dbc.cli_policy import add_debug_argument, dispatch
from tools.commands import (
    analyze,
    bench,
    bus_check,
    campaign,
    dbc_report,
    demo,
    fault_campaign,
    faults,
    identify,
    monitor,
    record,
    security,
    soak,
    solver_bench,
    studies,
    timing_bench,
    vcan,
)

DESCRIPTION = """User tools of the HIL NMPC prototype.

  demo          build what is missing, bring up the bus, run plant + ECU + recorder, report
  record        write every frame of a bus to a candump -L log (or .asc/.blf by extension)
  analyze       timing and control KPIs (and plots) from a trace and the DBC
  campaign      run the paper's scenario sets for several controllers on Dask; report beside the paper
  sweep         a grid over scenario keys x controllers x calibrations on Dask; report with plots
  montecarlo    uncertain car, tyres, road and wind: collision probability with 95 % intervals
  limits        the avoidance-limit map: smallest trigger gap per controller, speed and mu
  identify      identify the ECU's vehicle model from the plant (step steer, sweeps, ramps, braking)
  monitor       live terminal view of the ECU's mode, counters, solve time, latency, tracking, bus load
  vcan          bring vcan0 up (`hil vcan up`) or say why it cannot (`hil vcan status`)
  bus-check     two processes exchange protected frames; round trip, losses, rejections
  dbc-report    messages, senders, cycle times, bus load, unprotected messages
  faults        a gateway between an ECU-side and a plant-side bus that drops, delays, duplicates... frames
  fault-campaign  the standard fault matrix through the gateway; table, results.json and a plot
  keygen        make a key file for the SecOC-style profile (--key-file / HIL_SECOC_KEY_FILE, --secure)
  attack        forged, replayed and flooded frames and foreign joins against live runs; table, results.json, PNG
  timing-bench  the demo N times: latency, period jitter, solve time per run, against the targets
  solver-bench  the C solver alone on a recorded closed-loop sequence: phase times, iterations, solution check
  soak          the endurance run: the track for an hour (--duration) in real time; drift, wraps, memory
  bench         closed loop in one process against the plant model (no bus): solve times and KPIs

Bus specs (--bus): socketcan:vcan0 | loopback[:PORT] | auto | interface=NAME,channel=CH[,bitrate=N]
"""

COMMANDS = (demo, record, analyze, campaign, studies, identify, monitor, vcan, bus_check, dbc_report, faults, fault_campaign,
            security, timing_bench, solver_bench, bench, soak)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_debug_argument(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_subparser(sub)
    return parser


def domain_errors() -> tuple:
    """The errors a user fixes (one line, status 2); imported late, as the commands are."""
    from dbc.bus import BusSpecError
    from dbc.codec import ContractError
    from ecu.calibration import CalibrationError
    from plant.params import ParamsError
    from plant.scenario import ScenarioError
    from tools.analyze import AnalyzeError
    return (BusSpecError, ContractError, CalibrationError, ScenarioError, ParamsError, AnalyzeError, OSError)


def main(argv=None) -> int:
    """The ECU calibration (HIL_ECU_CALIBRATION) is checked before any command runs, so a bad
    name is one line and status 2 rather than an import error deep in a command."""
    from ecu.calibration import check_calibration
    return dispatch("hil", build_parser(), argv, domain_errors(), before=check_calibration)


if __name__ == "__main__":
    sys.exit(main())
