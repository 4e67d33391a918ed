"""Arenas: walls and obstacles the robots sense with their sonars and cannot pass through.

An arena file (YAML)::

    bounds: [xmin, ymin, xmax, ymax]     # metres: the walls, sensed and solid
    obstacles:
      - point: [x, y]                    # a post: a disc of ``radius`` m
        radius: 0.2
      - segment: [[x0, y0], [x1, y1]]    # a thin wall
      - polygon: [[x, y], [x, y], ...]   # a solid block (three corners or more)
    start: [xmin, ymin, xmax, ymax]      # optional: where the mock swarm places robots
    goal: [xmin, ymin, xmax, ymax]       # optional: where a run should end (metric)

Robot side and numpy only: the ``sim`` body senses and collides with it, the emulated
eBot firmware answers its sonar channels from it, and the lab's metrics measure
clearance and coverage against it.  Every query is vectorised over the arena's
primitives (and over rays or points), because the sim body asks on its tick path.

The eBot's geometry lives here too, so that the sim body, the emulated firmware and
the eBot body's ``ranges()`` agree: six sonars in the stream's channel order at
:data:`SONAR_BEARINGS`, mounted :data:`SONAR_OFFSET` m from the centre, readings kept
between :data:`RANGE_MIN` and :data:`RANGE_MAX` m, and a body of radius
:data:`EBOT_RADIUS` m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marabunta import files, yamlsafe
from marabunta.errors import ConfigError
from marabunta.geometry import POSITION_LIMIT, RangeReading
from marabunta.schema import describe

#: sonar bearings (rad, robot frame, CCW positive) in the stream's channel order:
#: right, front right, front, front left, left, back (the eBot API's ``robot_uS`` reverses
#: the first five into left .. right; the original marabunta used those five)
SONAR_BEARINGS = tuple(math.radians(a) for a in (-90.0, -45.0, 0.0, 45.0, 90.0, 180.0))
_BEARINGS = np.asarray(SONAR_BEARINGS)
SONAR_OFFSET = 0.05
"""Distance (m) from the robot's centre to each sonar, along its bearing."""
RANGE_MIN = 0.15
RANGE_MAX = 1.0
"""The readings a body reports (m): the original's kept range; outside it, no reading."""
EBOT_RADIUS = 0.075
"""The eBot as a disc (m): half its 15 cm housing."""

MAX_ARENA_BYTES = 1 << 20
MAX_OBSTACLES = 10_000
MAX_CORNERS = 1_000
_KEYS = frozenset(("bounds", "obstacles", "start", "goal"))


def _fail(source: str, key: str, message: str) -> ConfigError:
    return ConfigError(source, key, message)


def _number(source: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(source, key, f"must be a number, got {describe(value)}")
    v = float(value)
    if not math.isfinite(v) or abs(v) > POSITION_LIMIT:
        raise _fail(source, key, f"must be a finite number within ±{POSITION_LIMIT:g}, got {v!r}")
    return v


def _point(source: str, key: str, value: Any) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise _fail(source, key, f"must be a point [x, y], got {describe(value)}")
    return _number(source, f"{key}[0]", value[0]), _number(source, f"{key}[1]", value[1])


def _box(source: str, key: str, value: Any) -> tuple[float, float, float, float]:
    if not isinstance(value, list) or len(value) != 4:
        raise _fail(
            source, key, f"must be [xmin, ymin, xmax, ymax] in metres, got {describe(value)}"
        )
    x0, y0, x1, y1 = (_number(source, f"{key}[{i}]", v) for i, v in enumerate(value))
    if not (x1 > x0 and y1 > y0):
        raise _fail(source, key, f"must have xmax > xmin and ymax > ymin, got {value!r}")
    return x0, y0, x1, y1


@dataclass(frozen=True, eq=False)
class Arena:
    """Walls (the bounds' four sides) and obstacles: discs, segments and polygons."""

    bounds: tuple[float, float, float, float]
    discs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (cx, cy, r)
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # thin walls
    polygons: tuple[np.ndarray, ...] = ()  # (k, 2) corners each
    start: tuple[float, float, float, float] | None = None
    goal: tuple[float, float, float, float] | None = None
    source: str = "<arena>"

    def __post_init__(self) -> None:
        x0, y0, x1, y1 = self.bounds
        walls = [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
        edges = [np.column_stack([p, np.roll(p, -1, axis=0)]) for p in self.polygons]
        every = np.vstack([np.asarray(walls, float), self.segments.reshape(-1, 4), *edges])
        object.__setattr__(self, "_edges", every)  # every straight edge a ray can hit
        ex, ey = every[:, 2] - every[:, 0], every[:, 3] - every[:, 1]
        plain = [
            (float(a), float(b), float(c), float(d), max(float(c * c + d * d), 1e-300))
            for a, b, c, d in zip(every[:, 0], every[:, 1], ex, ey, strict=True)
        ]
        object.__setattr__(self, "_edge_list", plain)
        object.__setattr__(self, "_disc_list", [tuple(map(float, d)) for d in self.discs])
        polys = [[(float(px), float(py)) for px, py in p] for p in self.polygons]
        object.__setattr__(self, "_polygon_lists", polys)

    # -- queries ------------------------------------------------------------------
    def cast(self, x: Any, y: Any, angles: Any) -> np.ndarray:
        """Distance (m) from (x, y) along each world-frame angle to the first wall or
        obstacle (inf where nothing is hit).  ``x`` and ``y`` may be one origin or one per
        angle; an origin inside a disc is 0 away from it.  One vectorised pass over every
        ray and every primitive."""
        a = np.asarray(angles, dtype=float).reshape(-1, 1)
        ox = np.broadcast_to(np.asarray(x, dtype=float).reshape(-1, 1), a.shape)
        oy = np.broadcast_to(np.asarray(y, dtype=float).reshape(-1, 1), a.shape)
        dx, dy = np.cos(a), np.sin(a)
        e: np.ndarray = self._edges  # type: ignore[attr-defined]
        ex, ey = e[:, 2] - e[:, 0], e[:, 3] - e[:, 1]
        wx, wy = e[:, 0] - ox, e[:, 1] - oy
        denom = dx * ey - dy * ex  # (rays, edges)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wx * ey - wy * ex) / denom
            s = (wx * dy - wy * dx) / denom
        hit = (np.abs(denom) > 1e-12) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
        best = np.where(hit, t, np.inf).min(axis=1)
        d = self.discs
        if len(d):
            cx, cy, r = d[:, 0] - ox, d[:, 1] - oy, d[:, 2]
            b = cx * dx + cy * dy
            disc = b * b - (cx * cx + cy * cy - r * r)
            root = np.sqrt(np.maximum(disc, 0.0))
            near, far = b - root, b + root
            td = np.where(near >= 0.0, near, np.where(far >= 0.0, 0.0, np.inf))
            td = np.where(disc >= 0.0, td, np.inf)
            best = np.minimum(best, td.min(axis=1))
        return best

    def solid(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Whether each point is outside the bounds or inside a disc or polygon."""
        xs, ys = np.asarray(xs, float), np.asarray(ys, float)
        x0, y0, x1, y1 = self.bounds
        out = (xs < x0) | (xs > x1) | (ys < y0) | (ys > y1)
        d = self.discs
        if len(d):
            dist2 = (xs[:, None] - d[:, 0]) ** 2 + (ys[:, None] - d[:, 1]) ** 2
            out |= (dist2 < d[:, 2] ** 2).any(axis=1)
        for p in self.polygons:
            out |= _inside_polygon(xs, ys, p)
        return out

    def distance(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Signed clearance of each point (m): the distance to the nearest wall or obstacle
        surface, negative inside a solid (or outside the bounds)."""
        xs, ys = np.asarray(xs, float).ravel(), np.asarray(ys, float).ravel()
        e: np.ndarray = self._edges  # type: ignore[attr-defined]
        ex, ey = e[:, 2] - e[:, 0], e[:, 3] - e[:, 1]
        px, py = xs[:, None] - e[:, 0], ys[:, None] - e[:, 1]
        length2 = np.maximum(ex * ex + ey * ey, 1e-300)
        u = np.clip((px * ex + py * ey) / length2, 0.0, 1.0)
        best = np.hypot(px - u * ex, py - u * ey).min(axis=1)
        d = self.discs
        if len(d):
            rim = np.abs(np.hypot(xs[:, None] - d[:, 0], ys[:, None] - d[:, 1]) - d[:, 2])
            best = np.minimum(best, rim.min(axis=1))
        return np.where(self.solid(xs, ys), -best, best)

    def clearance(self, x: float, y: float) -> float:
        """:meth:`distance` of one point, in plain floats (what the bodies' physics asks
        at a tick: a numpy call per primitive would cost more than the arithmetic)."""
        best = math.inf
        for ax, ay, ex, ey, length2 in self._edge_list:  # type: ignore[attr-defined]
            px, py = x - ax, y - ay
            u = (px * ex + py * ey) / length2
            u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
            dist = math.hypot(px - u * ex, py - u * ey)
            if dist < best:
                best = dist
        inside = False
        for cx, cy, r in self._disc_list:  # type: ignore[attr-defined]
            centre = math.hypot(x - cx, y - cy)
            best = min(best, abs(centre - r))
            inside = inside or centre < r
        x0, y0, x1, y1 = self.bounds
        if inside or not (x0 <= x <= x1 and y0 <= y <= y1):
            return -best
        for poly in self._polygon_lists:  # type: ignore[attr-defined]
            if _inside_one(x, y, poly):
                return -best
        return best

    def overlaps(self, x: float, y: float, radius: float) -> bool:
        """Whether a disc of ``radius`` at (x, y) touches a wall or an obstacle."""
        return self.clearance(x, y) < radius

    def free_mask(self, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell centres (xs, ys) of a ``step`` m grid over the bounds and which are free."""
        x0, y0, x1, y1 = self.bounds
        nx, ny = max(1, round((x1 - x0) / step)), max(1, round((y1 - y0) / step))
        gx = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
        gy = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
        xs, ys = (v.ravel() for v in np.meshgrid(gx, gy))
        return xs, ys, ~self.solid(xs, ys)

    def free_area(self, step: float = 0.02) -> float:
        """The floor's area not covered by obstacles (m²), on a ``step`` m grid."""
        x0, y0, x1, y1 = self.bounds
        _, _, free = self.free_mask(step)
        return float(free.mean()) * (x1 - x0) * (y1 - y0)

    # -- sensing --------------------------------------------------------------------
    def sonar(self, x: float, y: float, heading: float, offset: float = SONAR_OFFSET) -> np.ndarray:
        """True distances (m) the six sonars of a robot at (x, y, heading) measure, each
        from its mount ``offset`` m out along its bearing (inf: no echo)."""
        angles = heading + _BEARINGS
        return self.cast(x + offset * np.cos(angles), y + offset * np.sin(angles), angles)

    def place(
        self, n: int, seed: int, radius: float = EBOT_RADIUS, gap: float = 0.05
    ) -> list[tuple[float, float]]:
        """``n`` seeded start positions in the start region (the bounds if none): each disc
        of ``radius`` clear of the arena by ``gap`` and of the others by ``gap``."""
        rng = np.random.default_rng(seed)
        x0, y0, x1, y1 = self.start or self.bounds
        room = f"has no room for {n} robots of radius {radius:g} m"
        # discs at least 2r + gap apart cover at least n·π(r + gap/2)² of the region
        if n * math.pi * (radius + gap / 2) ** 2 > (x1 - x0) * (y1 - y0):
            raise _fail(self.source, "start", room)
        spots = np.empty((n, 2))
        k = 0
        for _ in range(100 * n + 1000):
            if k == n:
                break
            x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
            if self.clearance(x, y) < radius + gap:
                continue
            if k and np.min(np.hypot(spots[:k, 0] - x, spots[:k, 1] - y)) < 2 * radius + gap:
                continue
            spots[k] = x, y
            k += 1
        if k < n:
            raise _fail(self.source, "start", room)
        return [(float(a), float(b)) for a, b in spots]


def _inside_one(x: float, y: float, poly: list[tuple[float, float]]) -> bool:
    """Even-odd rule for one point, in plain floats."""
    inside = False
    ax, ay = poly[-1]
    for bx, by in poly:
        if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
            inside = not inside
        ax, ay = bx, by
    return inside


def _inside_polygon(xs: np.ndarray, ys: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Even-odd rule: a horizontal ray from each point crosses the edges an odd number of times."""
    ax, ay = p[:, 0], p[:, 1]
    bx, by = np.roll(ax, -1), np.roll(ay, -1)
    yy = ys[:, None]
    straddle = (ay > yy) != (by > yy)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross_x = ax + (yy - ay) * (bx - ax) / (by - ay)
    return ((straddle & (xs[:, None] < cross_x)).sum(axis=1) % 2) == 1


def from_mapping(data: Any, source: str = "<arena>") -> Arena:
    """Validate parsed YAML into an :class:`Arena` (ConfigError naming ``source`` and the key)."""
    if not isinstance(data, dict):
        raise _fail(source, "", f"must be a mapping with bounds, got {describe(data)}")
    unknown = sorted(str(k) for k in data if k not in _KEYS)
    if unknown:
        raise _fail(source, unknown[0], "unknown key (expected bounds, obstacles, start, goal)")
    if "bounds" not in data:
        raise _fail(source, "bounds", "is required: [xmin, ymin, xmax, ymax] in metres")
    bounds = _box(source, "bounds", data["bounds"])
    regions = {}
    for name in ("start", "goal"):
        if data.get(name) is not None:
            box = _box(source, name, data[name])
            if not (
                bounds[0] <= box[0]
                and box[2] <= bounds[2]
                and bounds[1] <= box[1]
                and box[3] <= bounds[3]
            ):
                raise _fail(source, name, f"must lie inside bounds {list(bounds)}, got {list(box)}")
            regions[name] = box
    obstacles = data.get("obstacles") or []
    if not isinstance(obstacles, list):
        raise _fail(source, "obstacles", f"must be a list, got {describe(obstacles)}")
    if len(obstacles) > MAX_OBSTACLES:
        raise _fail(source, "obstacles", f"at most {MAX_OBSTACLES} obstacles, got {len(obstacles)}")
    discs: list[tuple[float, float, float]] = []
    segments: list[tuple[float, float, float, float]] = []
    polygons: list[np.ndarray] = []
    for i, ob in enumerate(obstacles):
        key = f"obstacles[{i}]"
        if not isinstance(ob, dict):
            raise _fail(
                source, key, f"must be a mapping (point, segment or polygon), got {describe(ob)}"
            )
        kinds = [k for k in ("point", "segment", "polygon") if k in ob]
        if len(kinds) != 1:
            raise _fail(source, key, "must have exactly one of point, segment, polygon")
        kind = kinds[0]
        allowed = {kind, "radius"} if kind == "point" else {kind}
        extra = sorted(str(k) for k in ob if k not in allowed)
        if extra:
            raise _fail(source, f"{key}.{extra[0]}", f"unknown key for a {kind}")
        if kind == "point":
            x, y = _point(source, f"{key}.point", ob["point"])
            if "radius" not in ob:
                raise _fail(source, f"{key}.radius", "is required for a point (m)")
            r = _number(source, f"{key}.radius", ob["radius"])
            if not r > 0:
                raise _fail(source, f"{key}.radius", f"must be positive, got {r!r}")
            discs.append((x, y, r))
        elif kind == "segment":
            ends = ob["segment"]
            if not isinstance(ends, list) or len(ends) != 2:
                raise _fail(source, f"{key}.segment", "must be two points [[x0, y0], [x1, y1]]")
            a = _point(source, f"{key}.segment[0]", ends[0])
            b = _point(source, f"{key}.segment[1]", ends[1])
            if a == b:
                raise _fail(source, f"{key}.segment", "must join two different points")
            segments.append((*a, *b))
        else:
            corners = ob["polygon"]
            if not isinstance(corners, list) or not 3 <= len(corners) <= MAX_CORNERS:
                raise _fail(
                    source,
                    f"{key}.polygon",
                    f"must be a list of 3 to {MAX_CORNERS} points [[x, y], ...]",
                )
            pts = np.array(
                [_point(source, f"{key}.polygon[{j}]", c) for j, c in enumerate(corners)]
            )
            area = 0.5 * float(
                np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
            )
            if abs(area) < 1e-9:
                raise _fail(
                    source, f"{key}.polygon", "must enclose an area (its corners are in line)"
                )
            polygons.append(pts)
    return Arena(
        bounds=bounds,
        discs=np.array(discs, float).reshape(-1, 3),
        segments=np.array(segments, float).reshape(-1, 4),
        polygons=tuple(polygons),
        source=source,
        **regions,
    )


_CACHE: dict[tuple[str, int, int], Arena] = {}


def load_arena(path: str | Path) -> Arena:
    """Read and validate an arena file (bounded read; ConfigError naming the file and key)."""
    p = Path(path)
    source = str(p)
    try:
        st = p.stat()
        cache_key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    except OSError:
        cache_key = None
    if cache_key is not None and cache_key in _CACHE:
        return _CACHE[cache_key]
    try:
        data = yamlsafe.load_file(p, MAX_ARENA_BYTES)
    except files.FileProblem as err:
        raise _fail(source, "", f"cannot read the arena file: it {err}") from None
    except yamlsafe.YamlError as err:
        raise _fail(source, "", f"is not valid YAML: {err}") from None
    arena = from_mapping(data, source)
    if cache_key is not None:
        _CACHE[cache_key] = arena
    return arena


def readings(distances: Any, noise: np.ndarray | None = None) -> tuple[RangeReading, ...]:
    """The kept readings of the six sonars from their distances (m; inf or None: no echo),
    plus ``noise`` (m) if given: those within [RANGE_MIN, RANGE_MAX], with their bearings."""
    out = []
    for i, (bearing, d) in enumerate(zip(SONAR_BEARINGS, distances, strict=True)):
        if d is None:
            continue
        value = float(d) + (float(noise[i]) if noise is not None else 0.0)
        if RANGE_MIN <= value <= RANGE_MAX:
            out.append(RangeReading(bearing, value))
    return tuple(out)


__all__ = [
    "EBOT_RADIUS",
    "RANGE_MAX",
    "RANGE_MIN",
    "SONAR_BEARINGS",
    "SONAR_OFFSET",
    "Arena",
    "from_mapping",
    "load_arena",
    "readings",
]
