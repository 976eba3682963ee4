"""Gaussian-process beliefs over target presence: one GP per target, batched and updated incrementally.

Each target ``j`` has a zero-mean GP over ``(x, y, t)`` with a Matérn (nu = 1.5) kernel on the scaled distance
``r = sqrt(|dp|^2 / l_s^2 + dt^2 / l_t^2)`` and prior variance 1: the kernel of scikit-learn's
``Matern(length_scale=[l_s, l_s, l_t], nu=1.5)``. Observations are noise-free binary presence values with a small
jitter on the diagonal (scikit-learn's ``alpha``).

All targets share one table of observation *rows* (oldest first). A row belongs to some targets and not to others
(``member``), and carries one value per target (``values``). For target ``j`` the covariance over the table is
``K~_j = M_j (K + jitter I) M_j + (I - M_j)``, ``M_j = diag(member_j)``: rows that do not belong to ``j`` are
decoupled unit-variance dummies that contribute nothing to its posterior. The inverses ``P_j = K~_j^{-1}`` are kept
for all targets at once and updated by block formulas: appending rows uses the Schur complement, dropping the
oldest rows (the sliding time window) uses the inverse of a leading block. Neither refits from scratch.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

SQRT3 = np.sqrt(3.0)
# Added to the kernel's diagonal (scikit-learn's ``alpha``): keeps the kernel matrix of near-duplicate rows invertible.
GP_JITTER = 1e-6

# Incremental inverse updates accumulate round-off; a fresh inverse every this many updates bounds the drift
# (measured: < 1e-10 after 500 steps without it, so this is a safety margin, not a correction that matters).
REFRESH_INTERVAL = 256


def matern32(scaled_sq_dist: np.ndarray) -> np.ndarray:
    """Matérn nu=1.5 correlation ``(1 + sqrt(3) r) exp(-sqrt(3) r)`` of squared scaled distances ``r^2``."""
    r = SQRT3 * np.sqrt(scaled_sq_dist)
    return (1.0 + r) * np.exp(-r)


class TargetBeliefs:
    """Batched GPs, one per target, over a shared table of observation rows.

    :param n_targets: number of targets N (one GP each)
    :param space_length_scale: spatial length scale l_s of the Matérn kernel
    :param time_length_scale: temporal length scale l_t of the Matérn kernel
    :param window: rows older than ``t_now - window`` are forgotten by :meth:`forget_before`
    :param jitter: added to the diagonal of the kernel matrix of member rows
    """

    def __init__(
        self,
        n_targets: int,
        space_length_scale: float,
        time_length_scale: float,
        window: float,
        jitter: float = GP_JITTER,
    ) -> None:
        self.n_targets = n_targets
        self.space_length_scale = space_length_scale
        self.time_length_scale = time_length_scale
        self.window = window
        self.jitter = jitter
        self.query_points = np.empty((0, 2))
        self.reset()

    def set_query_points(self, xy: np.ndarray) -> None:
        """Fix the points (Q, 2) that :meth:`predict_at_query_points` predicts at (the graph's nodes).

        The spatial distances of each row to these points are computed once, when the row is added.
        """
        self.query_points = np.asarray(xy, dtype=float)
        self._row_query_sq_dist = self._sq_dist_to_query(self.rows)

    def _sq_dist_to_query(self, rows: np.ndarray) -> np.ndarray:
        return ((rows[:, None, :2] - self.query_points[None, :, :]) ** 2).sum(-1)

    def reset(self) -> None:
        """Forget every observation."""
        n = self.n_targets
        self.rows = np.empty((0, 3))
        self.values = np.empty((n, 0))
        self.member = np.empty((n, 0), dtype=bool)
        self.precision = np.empty((n, 0, 0))
        self._row_query_sq_dist = np.empty((0, len(self.query_points)))
        self._alpha: np.ndarray | None = None
        self._updates = 0

    @property
    def n_rows(self) -> int:
        """Number of observation rows currently in the window."""
        return self.rows.shape[0]

    def scaled_sq_dist(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Squared scaled distances between ``(x, y, t)`` rows ``a`` (n, 3) and ``b`` (m, 3)."""
        d_space = a[:, None, :2] - b[None, :, :2]
        d_time = a[:, None, 2] - b[None, :, 2]
        return (d_space**2).sum(-1) / self.space_length_scale**2 + d_time**2 / self.time_length_scale**2

    def _masked_block(self, kernel: np.ndarray, member_a: np.ndarray, member_b: np.ndarray) -> np.ndarray:
        """Per-target kernel block ``M_a K M_b`` of shape (N, n_a, n_b)."""
        return kernel[None] * (member_a[:, :, None] & member_b[:, None, :])

    def _own_block(self, rows: np.ndarray, member: np.ndarray) -> np.ndarray:
        """Per-target ``K~`` of ``rows`` with themselves: jittered members, unit dummies for non-members."""
        kernel = matern32(self.scaled_sq_dist(rows, rows)) + self.jitter * np.eye(len(rows))
        block = self._masked_block(kernel, member, member)
        diag = np.arange(len(rows))
        block[:, diag, diag] += ~member
        return block

    def add(self, rows: np.ndarray, values: np.ndarray, member: np.ndarray) -> None:
        """Append observation rows.

        :param rows: (b, 3) positions and times ``(x, y, t)`` of the new rows
        :param values: (N, b) observed value of each row for each target
        :param member: (N, b) whether each row belongs to each target's GP
        """
        if len(rows) == 0:
            return
        new_block = self._own_block(rows, member)
        if self.n_rows == 0:
            self.precision = np.linalg.inv(new_block)
        else:
            cross = self._masked_block(matern32(self.scaled_sq_dist(self.rows, rows)), self.member, member)
            p_cross = self.precision @ cross
            schur_inv = np.linalg.inv(new_block - cross.transpose(0, 2, 1) @ p_cross)
            top_right = -p_cross @ schur_inv
            n = self.n_rows
            precision = np.empty((self.n_targets, n + len(rows), n + len(rows)))
            precision[:, :n, :n] = self.precision - top_right @ p_cross.transpose(0, 2, 1)
            precision[:, :n, n:] = top_right
            precision[:, n:, :n] = top_right.transpose(0, 2, 1)
            precision[:, n:, n:] = schur_inv
            self.precision = precision
        self.rows = np.concatenate([self.rows, rows])
        self.values = np.concatenate([self.values, np.where(member, values, 0.0)], axis=1)
        self.member = np.concatenate([self.member, member], axis=1)
        self._row_query_sq_dist = np.concatenate([self._row_query_sq_dist, self._sq_dist_to_query(rows)])
        self._after_update()

    def forget_before(self, t_min: float) -> None:
        """Drop the rows observed before ``t_min`` (the oldest rows of the table)."""
        n_old = int(np.searchsorted(self.rows[:, 2], t_min, side="left"))
        if n_old == 0:
            return
        p11 = self.precision[:, :n_old, :n_old]
        p12 = self.precision[:, :n_old, n_old:]
        p22 = self.precision[:, n_old:, n_old:]
        self.precision = p22 - p12.transpose(0, 2, 1) @ np.linalg.solve(p11, p12)
        self.rows = self.rows[n_old:]
        self.values = self.values[:, n_old:]
        self.member = self.member[:, n_old:]
        self._row_query_sq_dist = self._row_query_sq_dist[n_old:]
        self._after_update()

    def _after_update(self) -> None:
        self._updates += 1
        if self._updates % REFRESH_INTERVAL == 0 and self.n_rows:
            self.precision = np.linalg.inv(self._own_block(self.rows, self.member))
        self.precision = 0.5 * (self.precision + self.precision.transpose(0, 2, 1))
        self._alpha = None

    def refit(self) -> None:
        """Recompute the inverses from scratch (the reference that the incremental updates must match)."""
        if self.n_rows:
            self.precision = np.linalg.inv(self._own_block(self.rows, self.member))
        self._alpha = None

    @property
    def alpha(self) -> np.ndarray:
        """(N, n) weights ``P_j y_j`` of the posterior mean, zero on non-member rows."""
        if self._alpha is None:
            self._alpha = np.einsum("jab,jb->ja", self.precision, self.values) * self.member
        return self._alpha

    def cross_covariance(self, row_sq_dist_space: np.ndarray, times: ArrayLike) -> np.ndarray:
        """Kernel between the rows and query points given their spatial squared distances.

        :param row_sq_dist_space: (n, Q) squared spatial distances between rows and query points
        :param times: (T,) query times
        :return: (n, T * Q) kernel values, time-major
        """
        times = np.asarray(times, dtype=float)
        d_time = (self.rows[:, 2:3] - times[None, :]) ** 2 / self.time_length_scale**2
        scaled = row_sq_dist_space[:, None, :] / self.space_length_scale**2 + d_time[:, :, None]
        return matern32(scaled).reshape(self.n_rows, len(times) * row_sq_dist_space.shape[1])

    def predict_from_cross(self, cross: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of every target at query points, from :meth:`cross_covariance`.

        :return: mean (N, Q) and variance (N, Q)
        """
        if self.n_rows == 0:
            shape = (self.n_targets, cross.shape[1])
            return np.zeros(shape), np.ones(shape)
        mean = self.alpha @ cross
        n_targets, n = self.n_targets, self.n_rows
        # The cross-covariance is shared by all targets, so one (N n, n) x (n, Q) product serves them all.
        weighted = (self._masked_precision().reshape(n_targets * n, n) @ cross).reshape(n_targets, n, -1)
        var = 1.0 - np.einsum("jaq,aq->jq", weighted, cross)
        return mean, np.maximum(var, 0.0)

    def _masked_precision(self) -> np.ndarray:
        """(N, n, n) the inverses with the dummy (non-member) rows and columns zeroed."""
        return self.precision * (self.member[:, :, None] & self.member[:, None, :])

    def predict_at_query_points(self, times: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance at the query points for each time in ``times``: (N, T * Q), time-major."""
        return self.predict_from_cross(self.cross_covariance(self._row_query_sq_dist, times))

    def predict(self, xy: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of every target at points ``xy`` (Q, 2) at time ``t``."""
        return self.predict_from_cross(self.cross_covariance(self._sq_dist_to_points(xy), [t]))

    def _sq_dist_to_points(self, xy: np.ndarray) -> np.ndarray:
        """(n, Q) squared spatial distances between the rows and points ``xy`` (Q, 2)."""
        return ((self.rows[:, None, :2] - np.asarray(xy, dtype=float)[None, :, :]) ** 2).sum(-1)

    def variance_of_each_at(self, xy: np.ndarray, t: float) -> np.ndarray:
        """(N,) the posterior variance of target ``j`` at its own point ``xy[j]`` (xy: (N, 2)) at time ``t``.

        The diagonal of :meth:`predict`'s variance at ``xy``, without the other targets' N - 1 points each.
        """
        if self.n_rows == 0:
            return np.ones(self.n_targets)
        cross = self.cross_covariance(self._sq_dist_to_points(xy), [t])  # (n, N): column j is target j's point
        var = 1.0 - np.einsum("aj,jab,bj->j", cross, self._masked_precision(), cross)
        return np.maximum(var, 0.0)
