"""The `mgncs` command line: one entry point, one module per group of subcommands.

Each command module exposes ``register(subparsers)`` which adds its subcommands and sets
``func`` on them; ``func(args)`` returns the exit code. Errors the user can fix are raised as
``UserError`` (or ``sim_plant.errors.CaseError``/``ValueError``) and printed as one line.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys

# Modules that contribute subcommands, in the order they appear in --help.
COMMAND_MODULES = [
    "analysis.commands.plant",
    "analysis.commands.region",
    "analysis.commands.boundary",
    "analysis.commands.dos",
    "analysis.commands.simulate",
    "analysis.commands.montecarlo",
    "analysis.commands.campaign",
    "analysis.commands.bag",
    "analysis.commands.demo",
    "analysis.commands.paper",
    "analysis.commands.ros",
]


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mgncs",
        description="Islanded-microgrid networked-control toolkit: plant model, stability regions "
        "in the (reporting period h, delay tau) plane, simulation and ROS 2 runs.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


# A value that starts with '-' but is a number or a range such as -1:1:5 or -0.1,0.3, never an option.
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")

SIGPIPE_EXIT = 141  # 128 + SIGPIPE: what a shell reports for a tool whose reader went away (`| head`)


def _value_options(parser: argparse.ArgumentParser) -> set[str]:
    """Option strings of `parser` and of all its subcommands that take exactly one value."""
    out: set[str] = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _value_options(sub)
        elif action.option_strings and action.nargs is None:
            out.update(action.option_strings)
    return out


def join_negative_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """['--tau', '-1:1:5'] -> ['--tau=-1:1:5'] for options that take one value, so that the value reaches
    the command (which can say what is wrong with it) instead of argparse reading it as an unknown option.
    Only values that start with '-' and a digit (or '-.' and a digit) are joined: no option of mgncs looks
    like that."""
    options = _value_options(parser)
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            out.extend(argv[i:])
            break
        if a in options and i + 1 < len(argv) and _NEGATIVE_VALUE.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _stdout_gone() -> int:
    """The reader of stdout has gone (e.g. `mgncs ... | head`): end quietly, as the Python docs' "Note on
    SIGPIPE" recommends: point stdout at devnull so that the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout without a file descriptor (captured in tests)
        pass
    return SIGPIPE_EXIT


def main(argv: list[str] | None = None) -> int:
    from sim_plant.errors import CaseError

    if argv is None and sys.argv[1:2] == ["inject"]:
        # `mgncs inject` does nothing time-critical, but its start-up (0.3 s of CPU, mostly the imports below)
        # ran at the priority of the realtime plant of the run it changes, on the same cores
        try:
            os.nice(19)
        except OSError:
            pass
    parser = build_parser()
    args = parser.parse_args(join_negative_values(parser, list(sys.argv[1:] if argv is None else argv)))
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # inside the try: a reader that went away shows up here, not at exit
        return code
    except BrokenPipeError:  # before OSError, which it is
        return _stdout_gone()
    # OSError: a file problem no reader has put into words; it is still the user's, and one line
    except (UserError, CaseError, ValueError, OSError) as exc:
        print(f"mgncs {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mgncs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # `python -m analysis.cli` runs this file as __main__: use the module the commands import, so that
    # their UserError is the one caught above
    from analysis.cli import main as _main

    sys.exit(_main())
