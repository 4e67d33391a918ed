"""The ``marabunta`` command line: thin on purpose.

Each sub-command lives next to the code it drives, in a module with an
``add_parser(subparsers)`` function that sets ``handler`` (``args -> int``).
Only the module of the command being run is imported, so ``marabunta run`` on a
robot never loads the lab side (swarm launcher, analysis, theory, plots, fleet).

Errors become exit statuses here: a :class:`~marabunta.errors.UserError` (bad
config, bad argument, missing dependency) prints one line and exits 2 with no
traceback; a :class:`~marabunta.errors.RetryableError` (a port in use, a device
not there yet) exits 75 (``EX_TEMPFAIL``) so systemd may restart; any other
:class:`~marabunta.errors.MarabuntaError` prints one line and exits 1.  ``swarm`` and
``analyse`` return 3 (:data:`~marabunta.errors.EXIT_INVALID`) themselves for a
measurement that ran but did not hold its clock.
"""

from __future__ import annotations

import importlib
import logging
import sys
from collections.abc import Sequence

from marabunta import __version__
from marabunta.cli_base import ArgumentParser
from marabunta.errors import EXIT_RETRY, EXIT_USER, MarabuntaError, RetryableError, UserError

#: command -> (module with add_parser, one-line help).  Robot-side commands first.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("marabunta.runtime.cli", "run one robot (the process each robot's computer runs)"),
    "serve": ("marabunta.runtime.cli", "the robot's service: run when the lab says start"),
    "check": ("marabunta.runtime.cli", "validate a robot's config, key, bus and body, then exit"),
    "status": ("marabunta.runtime.cli", "what this robot's service is doing, and its runs"),
    "keygen": ("marabunta.runtime.cli", "write a new random swarm key file"),
    "tune": ("marabunta.runtime.tune_cli", "Ziegler-Nichols relay tuning of the heading PID"),
    "swarm": ("marabunta.lab.swarm.cli", "run a mock swarm of robot processes over loopback"),
    "analyse": ("marabunta.lab.analysis.cli", "measured H²/N of runs beside the theory"),
    "theory": ("marabunta.lab.theory.cli", "the linear-theory design tool"),
    "fleet": ("marabunta.lab.fleet.cli", "deploy, start, stop and collect a real swarm over ssh"),
    "watch": ("marabunta.lab.watch.cli", "watch a swarm live in a browser (lab side)"),
}


def _command_of(argv: Sequence[str]) -> str | None:
    for arg in argv:
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def build_parser(argv: Sequence[str] = ()) -> ArgumentParser:
    """The parser; only the module of the command named in ``argv`` is imported."""
    parser = ArgumentParser(
        prog="marabunta",
        description="Leader-follower heading consensus for robot swarms.",
    )
    parser.add_argument("--version", action="version", version=f"marabunta {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=ArgumentParser)
    sub.required = True
    chosen = _command_of(argv)
    loaded: set[str] = set()
    for name, (module, help_text) in COMMANDS.items():
        if name == chosen or (chosen is not None and module == COMMANDS[chosen][0]):
            if module not in loaded:
                try:
                    mod = importlib.import_module(module)
                except ModuleNotFoundError as err:
                    if err.name != module:
                        raise
                    continue  # a command not installed in this build
                mod.add_parser(sub)
                loaded.add(module)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _one_line(err: BaseException) -> str:
    """The message on one line whatever it holds (a file name with a newline, say)."""
    return " ".join(str(err).splitlines())


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.error(f"{args.command}: this command is not available in this installation")
    try:
        return int(handler(args) or 0)
    except UserError as err:
        print(f"marabunta: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USER
    except RetryableError as err:
        print(f"marabunta: {_one_line(err)} (temporary; retry)", file=sys.stderr)
        return EXIT_RETRY
    except MarabuntaError as err:
        print(f"marabunta: {type(err).__name__}: {_one_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("marabunta: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
