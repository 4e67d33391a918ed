"""The defaults of a robot and of a mock-swarm run, defined once.

Config (:mod:`marabunta.config`), the runtime, the mock-swarm launcher and the
analysis all read these; nothing else spells the numbers.  A run's log header
records the values actually used (``period``, ``speedup``, the whole config), and
the analysis reads them from there, never from here: these are only what a config
or a command line gets when it says nothing.
"""

from __future__ import annotations

# -- robot (config sections) ---------------------------------------------------------

#: ΔT, the control period (s): one tick, one broadcast, one consensus update (paper: 0.1 s)
PERIOD = 0.1
#: forward speed while steering (m/s)
CRUISE_SPEED = 0.05
#: seconds without news before a neighbour leaves the consensus
TTL = 1.5
#: robots in a swarm (the paper's experiment: 10 followers and a leader)
SWARM_SIZE = 11
#: ring neighbours of a config that says nothing
RING_K = 2
#: seconds between fsyncs of the log
FSYNC_INTERVAL = 1.0

# -- mock swarm (marabunta swarm) --------------------------------------------------------

#: leader frequency (Hz) of the main job
FREQUENCY = 0.04
#: measured leader periods
PERIODS = 4.0
#: clock seconds run before the measured window
SETTLE = 20.0
#: time acceleration of a mock swarm
SWARM_SPEEDUP = 10.0
#: time acceleration of ``marabunta run`` (a real robot: none)
RUN_SPEEDUP = 1.0

__all__ = [
    "CRUISE_SPEED",
    "FREQUENCY",
    "FSYNC_INTERVAL",
    "PERIOD",
    "PERIODS",
    "RING_K",
    "RUN_SPEEDUP",
    "SETTLE",
    "SWARM_SIZE",
    "SWARM_SPEEDUP",
    "TTL",
]
