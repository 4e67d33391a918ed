"""Command-line entry points of the analysis package: ``theory`` and ``analyse``."""

from __future__ import annotations

import argparse


def add_parsers(sub: argparse._SubParsersAction) -> None:
    from marabunta.analysis import analyse_cli, theory_cli

    theory_cli.add_parser(sub)
    analyse_cli.add_parser(sub)
