"""The subcommands of `hil`, one module each (as cantools' subparsers): every module has
`add_subparser(subparsers)`, which defines the command's arguments and sets `func`, the
function that runs it. The work itself lives in the tools module the command names; these
modules only parse. tools/cli.py lists them in the order `hil --help` shows."""
