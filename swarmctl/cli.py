"""The ``swarmctl`` command line: a table of subcommands, each in its own module.

Each module in ``swarmctl.commands`` provides ``add_arguments(parser)`` and
``run(args) -> int``. Modules are imported lazily so ``swarmctl check`` does not
pay for matplotlib or MAVLink imports. A :class:`~swarmctl.errors.UserError`
becomes one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from swarmctl import __version__
from swarmctl.errors import UserError

__all__ = ["main"]

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("swarmctl.commands.fly", "fly a mission file against vehicles (or the bundled SITL)"),
    "check": ("swarmctl.commands.check", "validate a mission file without flying"),
    "keygen": ("swarmctl.commands.keygen", "write a new MAVLink 2 signing key file (mode 0600)"),
    "experiment": (
        "swarmctl.commands.experiment",
        "run fast-time flocking episodes (no network) and summarise them",
    ),
    "plot": ("swarmctl.commands.plot", "turn experiment results or a flight log into PNG figures"),
    "replay": ("swarmctl.commands.replay", "open the web console on a recorded flight or trace"),
    "demo": ("swarmctl.commands.demo", "print a few steps of the flocking law on a small swarm"),
}


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarmctl", description="Fly drone swarms with the adaptive-weight flocking law."
    )
    parser.add_argument("--version", action="version", version=f"swarmctl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Only the chosen subcommand's module is imported.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(args_list)
    args = parser.parse_args(args_list)
    run = getattr(args, "_run", None)
    if run is None:
        parser.print_help()
        return 2
    try:
        code: int = run(args)
    except UserError as err:
        print(f"swarmctl {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"swarmctl {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (``swarmctl check ... | head``): stop quietly, as Unix tools do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    return code


if __name__ == "__main__":
    raise SystemExit(main())
