"""marabunta: leader-follower heading consensus for robot swarms.

The robot side, in the direction data flows (sensors and network, behaviour,
actuators and logs); it never imports the lab side:

- ``comms``         the bus interface and registry, the wire format, freshness, keys,
                    the neighbour table; buses ``udp``, ``virtual``, ``xbee``
- ``body``          what moves: ``sim`` (a simulated differential drive) and ``ebot``
                    (the real robot's serial protocol, driver and body)
- ``localisation``  the eBot's Kalman pose estimate
- ``control``       the heading PID and its relay (Ziegler–Nichols) tuning
- ``behaviour``     heading consensus, the rotating leader, interaction networks, ``k: auto``
- ``model``         the theory's numpy core that ``k: auto`` needs (ring response, phase locking)
- ``runtime``       clocks, the scheduler, the robot loop (``robot``) with its receive
                    path (``receive``), start-up (``startup``: the one place a robot is
                    built, for ``run``, ``serve``, ``check`` and the mock swarm), the
                    service, the CLI commands
- ``logs``          the JSON-Lines log format and its records, written here and read by
                    the lab
- ``config``        a robot's config (with ``schema``, ``yamlsafe``, ``defaults``)

The hardware doubles, ``emulators``: the eBot firmware and XBee modules on
pseudo-terminals, which the robot side starts as processes and never imports.

The lab side, ``lab``: ``swarm`` (the mock-swarm launcher), ``fleet`` (deploy, start,
collect over ssh), ``analysis`` (response from logs, validity, clock offsets, plots)
and ``theory`` (the collective frequency response and the paper's figures).
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
