"""`hil`: the user tools around ECU and plant."""

import argparse
import sys

DESCRIPTION = """User tools of the HIL NMPC prototype.

  demo        build what is missing, bring up the bus, run plant + ECU + recorder, report
  record      write every frame of a bus to a candump -L log (or .asc/.blf by extension)
  analyze     timing and control KPIs (and plots) from a trace and the DBC
  campaign    run the paper's scenario sets for several controllers on Dask; report beside the paper
  sweep       a grid over scenario keys x controllers x calibrations on Dask; report with plots
  montecarlo  uncertain car, tyres, road and wind: collision probability with 95 % intervals
  limits      the avoidance-limit map: smallest trigger gap per controller, speed and mu
  vcan        bring vcan0 up (`hil vcan up`) or say why it cannot (`hil vcan status`)
  bus-check   two processes exchange protected frames; round trip, losses, rejections
  dbc-report  messages, senders, cycle times, bus load, unprotected messages
  timing-bench  the demo N times: latency, period jitter, solve time per run, against the targets

Bus specs (--bus): socketcan:vcan0 | loopback[:PORT] | auto | interface=NAME,channel=CH[,bitrate=N]
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", help="run plant, ECU and recorder on a bus in real time and report")
    p.add_argument("--bus", default="auto", help="bus spec (default auto: vcan0 if usable, else loopback)")
    p.add_argument("--scenario", default="nominal", help="scenario name (`plant scenarios`) or file")
    p.add_argument("--controller", default="planar", help="planar | nl-bicycle | lin-bicycle")
    p.add_argument("-o", "--output", default="out/demo", help="directory for trace, truth, summaries, plots")
    p.add_argument("--json", action="store_true", help="print the report as JSON")

    p = sub.add_parser("record", help="record a bus to a candump -L log")
    p.add_argument("--bus", default="auto")
    p.add_argument("-o", "--output", required=True, help="output file; .log = candump -L, .asc, .blf, .csv")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")

    p = sub.add_parser("analyze", help="timing and control KPIs from a trace")
    p.add_argument("trace", help="candump -L log or any python-can log (.log .asc .blf .csv, .gz)")
    p.add_argument("--dbc", default=None, help="DBC file (default: the project's dbc/hil_nmpc.dbc)")
    p.add_argument("--truth", default=None, help="plant ground-truth CSV for g-g and Kamm-circle KPIs")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots to DIR")
    p.add_argument("--warmup", type=float, default=0.0, metavar="S", help="leave the first S seconds out of the ECU timing statistics")

    p = sub.add_parser("campaign", help="run scenario sets x controllers on Dask; report.md, results.json, results.parquet")
    from tools.campaign import add_args as _campaign_args
    _campaign_args(p)

    from tools.campaign import CONTROLLERS_DEFAULT, add_engine_args
    p = sub.add_parser("sweep", help="grid over scenario keys x controllers x calibrations; report.md + results.parquet")
    p.add_argument("spec", metavar="SPEC.toml", help="grid spec (example: tools/specs/sweep.toml)")
    add_engine_args(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--keep-traces", action="store_true", help="keep every run's trace (default: failures and worst runs)")

    p = sub.add_parser("montecarlo", help="uncertain plant and road: collision probability and DTC distribution")
    p.add_argument("spec", metavar="SPEC.toml", help="distributions (example: tools/specs/montecarlo.toml)")
    p.add_argument("--samples", type=int, default=200, metavar="N", help="samples per controller (default 200)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the draws (default 0)")
    add_engine_args(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--keep-traces", action="store_true", help="keep every run's trace (default: failures and worst runs)")
    p.add_argument("--json", action="store_true", help="print per controller collision_prob, ci95_low, ci95_high, dtc_m_p05")

    p = sub.add_parser("limits", help="smallest avoiding trigger gap per controller, speed and mu (bisection); heatmaps")
    p.add_argument("--controllers", default=CONTROLLERS_DEFAULT)
    p.add_argument("--speeds", default="60,70,80,90,100,110,120", metavar="KPH,...")
    p.add_argument("--mus", default="0.3,0.4,0.5,0.6,0.7,0.8,0.9,1.0", metavar="MU,...")
    p.add_argument("--gap-max", type=float, default=60.0, metavar="M", help="largest trigger gap searched [m]")
    add_engine_args(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--keep-traces", action="store_true", help="keep every run's trace (default: failed runs only)")
    p.add_argument("--json", action="store_true", help="print wall_s and cells [{controller, speed_kph, mu, min_gap_m}]")

    p = sub.add_parser("vcan", help="bring up vcan0 or tell why not")
    p.add_argument("action", choices=("up", "status"))
    p.add_argument("--channel", default="vcan0")

    p = sub.add_parser("bus-check", help="round trip of protected frames between two processes")
    p.add_argument("--bus", default="auto")
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("timing-bench", help="repeat the real-time demo; ECU timing figures per run and over runs")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--bus", default="loopback", help="bus spec (default loopback, as the ECU targets are set on)")
    p.add_argument("--scenario", default="nominal")
    p.add_argument("--controller", default="planar")
    p.add_argument("-o", "--output", default="out/timing", metavar="DIR")
    p.add_argument("--ecu-arg", action="append", metavar="ARG",
                   help="pass ARG to `ecu run` (repeatable), e.g. --ecu-arg=--speculate-lead-ms=0")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("dbc-report", help="DBC messages, cycle times, bus load at 500 kbit/s")
    p.add_argument("--dbc", default=None)
    p.add_argument("--json", action="store_true")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "demo":
        from tools import demo
        return demo.main(args)
    if args.command == "record":
        from tools import record
        return record.main(args)
    if args.command == "analyze":
        from tools import analyze
        return analyze.main(args)
    if args.command == "campaign":
        from tools import campaign
        return campaign.main(args)
    if args.command in ("sweep", "montecarlo", "limits"):
        import importlib
        return importlib.import_module(f"tools.{args.command}").main(args)
    if args.command == "vcan":
        from tools import vcan
        ok, message = (vcan.vcan_up if args.action == "up" else vcan.vcan_status)(args.channel)
        print(message, file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 1
    if args.command == "bus-check":
        from tools import bus_check
        return bus_check.main(args)
    if args.command == "timing-bench":
        from tools import timing_bench
        return timing_bench.main(args)
    if args.command == "dbc-report":
        from tools import dbc_report
        return dbc_report.main(args)
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
