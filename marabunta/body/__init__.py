"""Bodies: what moves.  The runtime asks for a pose estimate and commands heading and speed.

``sim`` is a simulated differential drive (the only simulated part of a mock
robot); a hardware driver slots in behind the same :class:`Body` interface.
"""

from marabunta.body.base import Body
from marabunta.body.registry import get_body, names, open_body

__all__ = ["Body", "get_body", "names", "open_body"]
