"""Interaction networks: who listens to whom.

Robots sit on a ring in robot-id order.  A ring with k neighbours links each
robot to k/2 robots on each side; ``all`` links everyone; ``explicit`` is a
given list.  k = size - 1 on a ring is all-to-all.
"""

from __future__ import annotations

from collections.abc import Sequence


def ring_neighbours(ids: Sequence[int], robot: int, k: int) -> frozenset[int]:
    """The k ring neighbours (k/2 each side, in sorted-id order) of ``robot``."""
    order = sorted(ids)
    n = len(order)
    if k % 2 or not 2 <= k <= n - 1:
        raise ValueError(f"k must be an even integer from 2 to {n - 1}, got {k}")
    pos = order.index(robot)
    half = k // 2
    out = {order[(pos + d) % n] for d in range(1, half + 1)}
    out |= {order[(pos - d) % n] for d in range(1, half + 1)}
    out.discard(robot)
    return frozenset(out)


def neighbour_set(
    kind: str, ids: Sequence[int], robot: int, k: int = 2, explicit: Sequence[int] = ()
) -> frozenset[int]:
    """The neighbour set of ``robot`` for a network ``kind`` (ring | all | explicit)."""
    if kind == "ring":
        return ring_neighbours(ids, robot, k)
    if kind == "all":
        return frozenset(i for i in ids if i != robot)
    if kind == "explicit":
        return frozenset(i for i in explicit if i != robot)
    raise ValueError(f"unknown network kind {kind!r}")
