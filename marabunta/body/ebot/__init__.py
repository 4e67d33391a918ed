"""The eBot: serial protocol, driver, and the ``ebot`` body (driver + Kalman localiser + PID).

:class:`EbotBody` is loaded on first access: it imports filterpy (through the
localiser), which only robots with the ``ebot`` body pay for; :mod:`.protocol` and
:mod:`.driver` import neither filterpy nor scipy.
"""

from __future__ import annotations

from typing import Any

__all__ = ["EbotBody", "EbotOptions"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from marabunta.body.ebot import body

        return getattr(body, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
