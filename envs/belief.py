"""Gaussian-process beliefs over target presence: one GP per target, over one shared table of rows.

Each target ``j`` has a zero-mean GP over ``(x, y, t)`` with a Matérn (nu = 1.5) kernel on the scaled distance
``r = sqrt(|dp|^2 / l_s^2 + dt^2 / l_t^2)`` and prior variance 1: the kernel of scikit-learn's
``Matern(length_scale=[l_s, l_s, l_t], nu=1.5)``. Observations are noise-free binary presence values with a small
jitter on the diagonal (scikit-learn's ``alpha``).

All targets share one table of observation *rows* (oldest first). A row belongs to some targets and not to others
(``member``), and carries one value per target (``values``). Target ``j``'s GP is conditioned on its member rows only.

The targets' member sets overlap almost entirely (the misses, the bulk of the rows, belong to every target that the
sample did not detect), so the work is shared: the *shared* rows U (members of at least half the targets) have one
inverse kernel matrix ``P = (K_UU + jitter I)^-1``, updated by block formulas when rows are appended (Schur
complement) and when the oldest leave the window (inverse of a leading block). Target ``j``'s member set is U less
the shared rows it does not own (``D_j``) plus its own rows outside U (``H_j``); both are small, and its posterior
follows from ``P`` by two exact block steps (dropping ``D_j`` from U by the inverse of ``P``'s ``D_j`` block, then
adding ``H_j`` by its Schur complement), folded into a small per-target matrix. A prediction at Q points then costs
one ``n_U x n_U`` by ``n_U x Q`` product for all targets, not one per target.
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
        self.shared = np.empty(0, dtype=bool)
        self.shared_precision = np.empty((0, 0))
        self._row_query_sq_dist = np.empty((0, len(self.query_points)))
        self._solver: _Solver | None = None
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

    def kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Matérn kernel matrix between rows ``a`` (n, 3) and ``b`` (m, 3), without jitter."""
        return matern32(self.scaled_sq_dist(a, b))

    def _jittered_kernel(self, rows: np.ndarray) -> np.ndarray:
        return self.kernel(rows, rows) + self.jitter * np.eye(len(rows))

    def add(self, rows: np.ndarray, values: np.ndarray, member: np.ndarray) -> None:
        """Append observation rows.

        :param rows: (b, 3) positions and times ``(x, y, t)`` of the new rows, not older than the table's newest
        :param values: (N, b) observed value of each row for each target
        :param member: (N, b) whether each row belongs to each target's GP
        """
        if len(rows) == 0:
            return
        shared = 2 * member.sum(0) >= self.n_targets
        new = rows[shared]
        if len(new) and not self.shared.any():
            self.shared_precision = np.linalg.inv(self._jittered_kernel(new))
        elif len(new):
            precision = self.shared_precision
            cross = self.kernel(self.rows[self.shared], new)
            p_cross = precision @ cross
            schur_inv = np.linalg.inv(self._jittered_kernel(new) - cross.T @ p_cross)
            top_right = -p_cross @ schur_inv
            self.shared_precision = np.block([[precision - top_right @ p_cross.T, top_right],
                                              [top_right.T, schur_inv]])  # fmt: skip
        self.rows = np.concatenate([self.rows, rows])
        self.values = np.concatenate([self.values, np.where(member, values, 0.0)], axis=1)
        self.member = np.concatenate([self.member, member], axis=1)
        self.shared = np.concatenate([self.shared, shared])
        self._row_query_sq_dist = np.concatenate([self._row_query_sq_dist, self._sq_dist_to_query(rows)])
        self._after_update()

    def forget_before(self, t_min: float) -> None:
        """Drop the rows observed before ``t_min`` (the oldest rows of the table)."""
        n_old = int(np.searchsorted(self.rows[:, 2], t_min, side="left"))
        if n_old == 0:
            return
        u_old = int(self.shared[:n_old].sum())
        if u_old:
            p11 = self.shared_precision[:u_old, :u_old]
            p12 = self.shared_precision[:u_old, u_old:]
            p22 = self.shared_precision[u_old:, u_old:]
            self.shared_precision = p22 - p12.T @ np.linalg.solve(p11, p12)
        self.rows = self.rows[n_old:]
        self.values = self.values[:, n_old:]
        self.member = self.member[:, n_old:]
        self.shared = self.shared[n_old:]
        self._row_query_sq_dist = self._row_query_sq_dist[n_old:]
        self._after_update()

    def _after_update(self) -> None:
        self._updates += 1
        if self._updates % REFRESH_INTERVAL == 0:
            self.refit()
        self.shared_precision = 0.5 * (self.shared_precision + self.shared_precision.T)
        self._solver = None

    def refit(self) -> None:
        """Recompute the shared inverse from scratch (the reference that the incremental updates must match)."""
        self.shared_precision = np.linalg.inv(self._jittered_kernel(self.rows[self.shared]))
        self._solver = None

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
        if self._solver is None:
            self._solver = _Solver(self)
        return self._solver.predict(cross)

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
        """(N,) the posterior variance of target ``j`` at its own point ``xy[j]`` (xy: (N, 2)) at time ``t``."""
        _, var = self.predict(xy, t)
        return np.diagonal(var).copy()


class _Solver:
    """What every prediction from one state of the table shares: the shared rows' weights and per-target folds.

    For target j, with u = P k_U (k the kernel between the rows and a query point):

    - dropping its non-member shared rows D from U: ``k_R^T K_RR^-1 k_R = k_U^T u - u_D^T A^-1 u_D``, ``A = P_DD``,
      and the weights of R are ``w = u - P_:D A^-1 u_D``;
    - adding its own rows H outside U: with ``r = k_H - K_HU w`` and ``S = K_HH - K_HU (P - P_:D A^-1 P_D:) K_UH``
      (jittered), the variance is ``1 - k_R^T K_RR^-1 k_R - r^T S^-1 r`` and the mean ``c^T k_U + g^T S^-1 r``,
      ``c = K_RR^-1 y_R`` (zero on D), ``g = y_H - K_HU c``.

    Both are quadratic and linear forms in ``x = [u_D; k_H - K_HU u]`` (``r = x_H + K_HU P_:D A^-1 u_D``), so each
    target keeps one small matrix ``M`` and vector ``m`` over its rows of x, padded to a common size.

    :param beliefs: the table
    """

    def __init__(self, beliefs: TargetBeliefs) -> None:
        member, rows, precision = beliefs.member, beliefs.rows, beliefs.shared_precision
        self.precision = precision
        self.shared = np.flatnonzero(beliefs.shared)
        self.extra = np.flatnonzero(~beliefs.shared & member.any(0))  # rows outside U that some target owns
        shared_member = member[:, self.shared]
        self.dropped = np.flatnonzero(~shared_member.all(0))  # positions in U that some target does not own
        self.active = member.any(1)
        # Per target, its dropped rows (positions in self.dropped) and own extra rows (positions in self.extra),
        # padded to common widths; padding is masked out of every matrix below.
        d_pos, d_mask = _padded(~shared_member[:, self.dropped])
        h_pos, h_mask = _padded(member[:, self.extra])
        d_u = self.dropped[d_pos]  # (N, d) positions in U
        d_pair = d_mask[:, :, None] & d_mask[:, None, :]
        h_pair = h_mask[:, :, None] & h_mask[:, None, :]
        a_inv = _masked_inverse(precision[d_u[:, :, None], d_u[:, None, :]], d_pair)  # (N, d, d)
        weighted_values = beliefs.values[:, self.shared] @ precision  # (N, n_U): P y_U
        dropped_weights = np.take_along_axis(weighted_values, d_u, axis=1) * d_mask
        shift = np.einsum("jde,je->jd", a_inv, dropped_weights)
        self.coefficients = weighted_values - np.einsum("ujd,jd->ju", precision[:, d_u], shift)  # c, zero on D
        k_hu = beliefs.kernel(rows[self.extra], rows[self.shared])
        self.k_hu_p = k_hu @ precision
        k_hh = beliefs._jittered_kernel(rows[self.extra])
        own_k_hu_p = self.k_hu_p[h_pos]  # (N, h, n_U)
        own_k_hu = k_hu[h_pos]
        bd = np.take_along_axis(own_k_hu_p, np.broadcast_to(d_u[:, None, :], (*h_pos.shape, d_u.shape[1])), axis=2)
        bd = bd * (h_mask[:, :, None] & d_mask[:, None, :])
        bd_a_inv = bd @ a_inv
        schur = (k_hh[h_pos[:, :, None], h_pos[:, None, :]] - own_k_hu_p @ own_k_hu.transpose(0, 2, 1)
                 + bd_a_inv @ bd.transpose(0, 2, 1))  # fmt: skip
        s_inv = _masked_inverse(schur, h_pair)
        own_values = np.take_along_axis(beliefs.values[:, self.extra], h_pos, axis=1)
        g = (own_values - np.einsum("jhu,ju->jh", own_k_hu, self.coefficients)) * h_mask
        n_d, n_h = d_pos.shape[1], h_pos.shape[1]
        transform = np.broadcast_to(np.eye(n_d + n_h), (len(member), n_d + n_h, n_d + n_h)).copy()
        transform[:, n_d:, :n_d] = bd_a_inv
        inner = np.zeros_like(transform)
        inner[:, :n_d, :n_d] = -a_inv
        inner[:, n_d:, n_d:] = s_inv
        self.quadratic = transform.transpose(0, 2, 1) @ inner @ transform
        linear = np.concatenate([np.zeros((len(member), n_d)), np.einsum("jhk,jk->jh", s_inv, g)], axis=1)
        self.linear = np.einsum("jba,jb->ja", transform, linear)
        self.index = np.concatenate([d_pos, len(self.dropped) + h_pos], axis=1)

    def predict(self, cross: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance (N, Q) at the query points whose kernel with the rows is ``cross`` (n, Q)."""
        n_targets, n_query = len(self.active), cross.shape[1]
        k_u = cross[self.shared]
        u = self.precision @ k_u
        base = (k_u * u).sum(0)
        x = np.concatenate([u[self.dropped], cross[self.extra] - self.k_hu_p @ k_u])
        if self.index.shape[1]:
            gathered = x[self.index]  # (N, width, Q)
            correction = (gathered * (self.quadratic @ gathered)).sum(1)
            mean = self.coefficients @ k_u + (self.linear[:, None, :] @ gathered)[:, 0]
        else:
            correction = np.zeros((n_targets, n_query))
            mean = self.coefficients @ k_u
        var = 1.0 - base[None] - correction
        mean[~self.active] = 0.0
        var[~self.active] = 1.0
        return mean, np.clip(var, 0.0, 1.0)


def _padded(owned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``owned`` (N, m), the positions of its True entries padded with 0 to a common width, and a mask."""
    counts = owned.sum(1)
    width = int(counts.max()) if owned.size else 0
    mask = np.arange(width)[None, :] < counts[:, None]
    positions = np.zeros((len(owned), width), dtype=np.int64)
    positions[mask] = np.nonzero(owned)[1]
    return positions, mask


def _masked_inverse(blocks: np.ndarray, pair: np.ndarray) -> np.ndarray:
    """Inverses of the (N, w, w) ``blocks`` restricted to the entries ``pair`` marks, zero elsewhere."""
    width = blocks.shape[-1]
    padding = ~np.diagonal(pair, axis1=1, axis2=2)  # (N, w): padded positions get a unit diagonal
    filled = np.where(pair, blocks, 0.0) + padding[:, :, None] * np.eye(width)
    return np.linalg.inv(filled) * pair
