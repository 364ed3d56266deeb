"""Arguments several subcommands share."""

from dbc.cli_policy import add_bus_argument  # noqa: F401  (re-exported for the command modules)
from ecu.layout import CONTROLLERS


def add_controller_argument(parser, default: str = "planar") -> None:
    parser.add_argument("--controller", default=default, choices=CONTROLLERS,
                        help="planar: the integrated NMPC; nl-bicycle, lin-bicycle: the paper's baselines")


def add_scenario_argument(parser, default: str = "nominal") -> None:
    parser.add_argument("--scenario", default=default, help="scenario name (`plant scenarios`) or a .toml file")


def controller_list(text: str) -> tuple[str, ...]:
    """argparse type of a comma-separated controller list; an unknown name is a usage error."""
    import argparse
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown controller(s) {', '.join(unknown) or '(none given)'}; "
                                         f"choose from {', '.join(CONTROLLERS)}")
    return names
