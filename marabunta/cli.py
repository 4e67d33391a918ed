"""The ``marabunta`` command line.

Sub-commands register themselves through ``add_parser(subparsers)`` functions
living next to the code they drive; each sets ``handler`` (``args -> int``) on
its parser.  This module only wires them together and turns errors into exit
statuses: a :class:`~marabunta.errors.UserError` (bad config, bad argument,
missing dependency) prints one line and exits 2 with no traceback; any other
:class:`~marabunta.errors.MarabuntaError` prints one line and exits 1.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import NoReturn

from marabunta import __version__
from marabunta.errors import MarabuntaError, UserError


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage mistake is a single line on stderr and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> ArgumentParser:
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

    from marabunta.analysis import cli as analysis_cli
    from marabunta.runtime import cli as runtime_cli

    runtime_cli.add_parsers(sub)
    analysis_cli.add_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        return int(args.handler(args) or 0)
    except UserError as err:
        print(f"marabunta: error: {err}", file=sys.stderr)
        return 2
    except MarabuntaError as err:
        print(f"marabunta: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("marabunta: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
