"""The argument parser every ``marabunta`` command uses (ground floor: no marabunta imports).

A usage mistake is one line on stderr and exit status 2, and options are never
abbreviated: ``--robot 5`` is an error, not a silent ``--robots 5``.
"""

from __future__ import annotations

import argparse
from typing import Any, NoReturn


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) and no prefix matching of long options."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")
