"""The eBot: serial protocol, driver, and the ``ebot`` body (driver + Kalman localiser + PID).

:class:`EbotBody` is loaded on first access.  Its localiser imports the engine it is
given: filterpy (and scipy) only for ``localiser: {engine: filterpy}``;
:mod:`.protocol` and :mod:`.driver` import neither.
"""

from __future__ import annotations

from typing import Any

__all__ = ["EbotBody", "EbotOptions"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from marabunta.body.ebot import body

        return getattr(body, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
