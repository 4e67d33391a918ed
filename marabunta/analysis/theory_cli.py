"""``marabunta theory ...`` (placeholder replaced by the theory work)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    return None
