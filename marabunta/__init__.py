"""marabunta: leader-follower heading consensus for robot swarms.

Packages, in the direction data flows:

- ``comms``      wire format, authenticated frames, pluggable buses (udp, virtual, ...)
- ``behaviour``  heading consensus and leader rotation over the neighbour table
- ``body``       what moves: the simulated differential drive (later the real driver)
- ``runtime``    the fixed-rate robot loop, clocks, JSON-Lines logs, the mock swarm
- ``analysis``   experimental response from logs and the linear consensus theory
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
