"""Target motion: smooth, seeded, partially random routes through the unit square at a constant speed.

Each target follows a Catmull-Rom spline through random waypoints (uniform in ``[WAYPOINT_MARGIN,
1 - WAYPOINT_MARGIN]^2``), traversed at constant speed along its arc length. The route is C1-smooth (no jumps in
heading), differs per target and per seed, and is known in closed form at every time, which the metrics and the
centralized critic use. The authors' code uses a TSP tour through random waypoints; any smooth seeded route at the
right speed serves the task (docs/design_notes.md).
"""

from __future__ import annotations

import numpy as np

# Waypoints keep this far from the border so that the spline's overshoot stays (almost always) inside the square.
WAYPOINT_MARGIN = 0.1
# Spline samples per waypoint segment and the arc-length spacing of the lookup table.
SAMPLES_PER_SEGMENT = 32
ARC_STEP = 0.002
# The first batch of waypoints assumes this gap between them; later batches add this many at a time.
WAYPOINT_GAP = 0.3
WAYPOINT_BATCH = 8


def _catmull_rom(points: np.ndarray) -> np.ndarray:
    """Dense samples of the uniform Catmull-Rom spline through ``points[1:-1]``."""
    s = np.linspace(0.0, 1.0, SAMPLES_PER_SEGMENT, endpoint=False)[:, None]
    p0, p1, p2, p3 = points[:-3], points[1:-2], points[2:-1], points[3:]
    segments = 0.5 * (
        2 * p1[:, None]
        + (p2 - p0)[:, None] * s
        + (2 * p0 - 5 * p1 + 4 * p2 - p3)[:, None] * s**2
        + (3 * p1 - p0 - 3 * p2 + p3)[:, None] * s**3
    )
    return segments.reshape(-1, 2)


class TargetRoutes:
    """Routes of ``n_targets`` targets, long enough for ``duration`` time units at ``speed``.

    :param rng: random generator that draws the waypoints
    :param n_targets: number of targets N
    :param speed: distance travelled per time unit
    :param duration: the longest time the routes must cover
    """

    def __init__(self, rng: np.random.Generator, n_targets: int, speed: float, duration: float) -> None:
        self.n_targets = n_targets
        self.speed = speed
        self.duration = duration
        length = speed * duration + 2 * ARC_STEP
        tables = [self._route_table(rng, length) for _ in range(n_targets)]
        n_samples = min(len(table) for table in tables)
        self._table = np.stack([table[:n_samples] for table in tables])  # (N, S, 2), arc-length spaced
        self._rows = np.arange(n_targets)

    @staticmethod
    def _route_table(rng: np.random.Generator, length: float) -> np.ndarray:
        """Positions every ``ARC_STEP`` of arc length along a fresh random route of at least ``length``."""
        # Waypoints are drawn in batches: enough for the length at a conservative gap (uniform points in the inner
        # square are about 0.4 apart on average), then more as needed.
        waypoints = rng.uniform(WAYPOINT_MARGIN, 1 - WAYPOINT_MARGIN, (4 + int(length / WAYPOINT_GAP), 2))
        while True:
            curve = _catmull_rom(waypoints)
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
            if arc[-1] >= length:
                break
            waypoints = np.vstack([waypoints, rng.uniform(WAYPOINT_MARGIN, 1 - WAYPOINT_MARGIN, (WAYPOINT_BATCH, 2))])
        grid = np.arange(0.0, arc[-1], ARC_STEP)
        table = np.stack([np.interp(grid, arc, curve[:, 0]), np.interp(grid, arc, curve[:, 1])], axis=1)
        return np.clip(table, 0.0, 1.0)

    def positions(self, t: float) -> np.ndarray:
        """(N, 2) positions at time ``t``."""
        index = self.speed * t / ARC_STEP
        low = min(int(index), self._table.shape[1] - 2)
        frac = min(index - low, 1.0)  # never past the table's end
        return (1 - frac) * self._table[:, low] + frac * self._table[:, low + 1]

    def velocities(self, t: float) -> np.ndarray:
        """(N, 2) velocities at time ``t`` (the tangent of the route times the speed)."""
        low = min(int(self.speed * t / ARC_STEP), self._table.shape[1] - 2)
        return (self._table[:, low + 1] - self._table[:, low]) * (self.speed / ARC_STEP)
