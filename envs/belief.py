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
follows from ``P`` by one exact correction: a quadratic form in ``|D_j| + |H_j|`` values, whose matrix is the inverse
of one small block gathered from a matrix that all targets share (see ``_Solver``). A prediction at Q points then
costs one ``n_U x n_U`` by ``n_U x Q`` product for all targets, not one per target.

The kernel between the rows and the query points at a time is kept until the next prediction at the query points, so
that a second prediction at an equal time computes the kernel of the rows added since only (the exponential is the
costliest part of a prediction). The posterior before the last append (:meth:`TargetBeliefs.predict_without_newest`,
the env's variance before a step's observations) follows from the prediction after it: the weights ``P k`` of the
shared rows before it are those after it, corrected by the appended rows (``n_U x b x Q``, not ``n_U^2 x Q``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

SQRT3 = np.sqrt(3.0)
# Added to the kernel's diagonal (scikit-learn's ``alpha``): keeps the kernel matrix of near-duplicate rows invertible.
GP_JITTER = 1e-6

# Incremental inverse updates accumulate round-off; a fresh inverse every this many updates bounds the drift
# (measured: < 1e-10 after 500 steps without it, so this is a safety margin, not a correction that matters).
REFRESH_INTERVAL = 256
# Up to this many entries (targets x rows^2) the per-target inverses are formed directly (``_DenseSolver``): at the
# default regime's tables (about 20-40 rows) that costs fewer numpy calls than the shared folds, measured beside them.
DENSE_SOLVER_MAX_ENTRIES = 8 * 40**2


def matern32(scaled_sq_dist: np.ndarray) -> np.ndarray:
    """Matérn nu=1.5 correlation ``(1 + sqrt(3) r) exp(-sqrt(3) r)`` of squared scaled distances ``r^2``."""
    return _matern32_in_place(np.array(scaled_sq_dist, dtype=float))


def _matern32_in_place(scaled_sq_dist: np.ndarray, decay: np.ndarray | None = None) -> np.ndarray:
    """:func:`matern32` written over its (float) argument; ``decay``, of its shape, is overwritten if given."""
    r = np.sqrt(scaled_sq_dist, out=scaled_sq_dist)
    decay = np.multiply(r, -SQRT3, out=decay)  # -sqrt(3) r
    np.subtract(1.0, decay, out=r)
    np.exp(decay, out=decay)
    r *= decay
    return r


def sq_dist_xy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) squared distances between the points ``a`` (n, >= 2) and ``b`` (m, >= 2) in their first two columns.

    ``dx^2 + dy^2`` in two outer differences: a sum over the last axis of a (n, m, 2) temporary costs several times
    more (and gives the same bits).
    """
    sq = np.subtract.outer(a[:, 0], b[:, 0])
    sq *= sq
    dy = np.subtract.outer(a[:, 1], b[:, 1])
    dy *= dy
    sq += dy
    return sq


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
        self._scratch = _Scratch()
        self.reset()

    def set_query_points(self, xy: np.ndarray) -> None:
        """Fix the points (Q, 2) that :meth:`predict_at_query_points` predicts at (the graph's nodes).

        The spatial distances of each row to these points are computed once, when the row is added.
        """
        self.query_points = np.asarray(xy, dtype=float)
        self._row_query_scaled_sq_dist = self._scaled_sq_dist_to_query(self.rows)
        self._query_kernels.clear()

    def _scaled_sq_dist_to_query(self, rows: np.ndarray) -> np.ndarray:
        """(b, Q) squared spatial distances of ``rows`` to the query points, divided by ``l_s^2``."""
        sq = sq_dist_xy(rows, self.query_points)
        sq /= self.space_length_scale**2
        return sq

    def reset(self) -> None:
        """Forget every observation."""
        n = self.n_targets
        self.rows = np.empty((0, 3))
        self.values = np.empty((n, 0))
        self.member = np.empty((n, 0), dtype=bool)
        self.shared = np.empty(0, dtype=bool)
        self.shared_precision = np.empty((0, 0))
        self._row_query_scaled_sq_dist = np.empty((0, len(self.query_points)))
        # The kernel between every row and the rows outside the shared set (n, n - n_U), columns in table order:
        # what the solver's folds need, grown by the appends' kernel instead of recomputed per solver.
        self._unshared_kernel = np.empty((0, 0))
        self._solver: _Solver | _DenseSolver | None = None
        self._updates = 0
        # Rows forgotten since the reset: a row's number since the reset is this plus its position in the table.
        self._n_forgotten = 0
        # The last prediction at the query points, per time: (number of its first row since the reset, its kernel
        # block (rows, Q)); the rows are still the table's while they have not been forgotten.
        self._query_kernels: dict[float, tuple[int, np.ndarray]] = {}
        self._cross_buffer = 0
        # Changes of the table (appends, forgetting, refits): what the kept weights and the last append refer to.
        self._changes = 0
        # The shared rows' weights P k_U (n_U, Q) of the last prediction at the query points, per time, and the table
        # change they belong to.
        self._kept_weights: tuple[int, dict[float, np.ndarray]] = (-1, {})
        self._last_append: _Append | None = None

    @property
    def n_rows(self) -> int:
        """Number of observation rows currently in the window."""
        return self.rows.shape[0]

    def scaled_sq_dist(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Squared scaled distances between ``(x, y, t)`` rows ``a`` (n, 3) and ``b`` (m, 3)."""
        d_time = np.subtract.outer(a[:, 2], b[:, 2])
        return sq_dist_xy(a, b) / self.space_length_scale**2 + d_time**2 / self.time_length_scale**2

    def kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Matérn kernel matrix between rows ``a`` (n, 3) and ``b`` (m, 3), without jitter."""
        return _matern32_in_place(self.scaled_sq_dist(a, b))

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
        n_old, precision = self.n_rows, self.shared_precision
        table_rows = np.concatenate([self.rows, rows])
        # One kernel for every pair that involves a new row: the Schur update and the unshared rows' kernel read it.
        new_kernel = self.kernel(table_rows, rows)  # (n_old + b, b)
        new_block = new_kernel[n_old:][shared][:, shared]
        new_block.flat[:: len(new_block) + 1] += self.jitter
        p_cross = np.zeros((len(precision), len(new_block)))  # P K_UB (old shared rows by new ones)
        before = _Append(n_old, len(rows), precision, p_cross, self._solver)
        if len(new_block) and not len(precision):
            self.shared_precision = np.linalg.inv(new_block)
        elif len(new_block):
            cross = new_kernel[:n_old][self.shared][:, shared]
            p_cross = before.p_cross = precision @ cross
            schur_inv = np.linalg.inv(new_block - cross.T @ p_cross)
            top_right = -p_cross @ schur_inv
            n_shared = len(precision)
            grown = np.empty((n_shared + len(new_block),) * 2)
            np.subtract(precision, top_right @ p_cross.T, out=grown[:n_shared, :n_shared])
            grown[:n_shared, n_shared:] = top_right
            grown[n_shared:, :n_shared] = top_right.T
            grown[n_shared:, n_shared:] = schur_inv
            self.shared_precision = grown
        self._unshared_kernel = _grown_unshared_kernel(self._unshared_kernel, new_kernel, self.shared, ~shared)
        self.rows = table_rows
        self.values = np.concatenate([self.values, np.where(member, values, 0.0)], axis=1)
        self.member = np.concatenate([self.member, member], axis=1)
        self.shared = np.concatenate([self.shared, shared])
        self._row_query_scaled_sq_dist = np.concatenate(
            [self._row_query_scaled_sq_dist, self._scaled_sq_dist_to_query(rows)]
        )
        self._after_update()
        before.change = self._changes
        self._last_append = before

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
        self._unshared_kernel = self._unshared_kernel[n_old:, n_old - u_old :]
        self.shared = self.shared[n_old:]
        self._row_query_scaled_sq_dist = self._row_query_scaled_sq_dist[n_old:]
        self._n_forgotten += n_old
        self._after_update()

    def _after_update(self) -> None:
        self._updates += 1
        if self._updates % REFRESH_INTERVAL == 0:
            self.refit()
        self.shared_precision = 0.5 * (self.shared_precision + self.shared_precision.T)
        self._changed()

    def refit(self) -> None:
        """Recompute the shared inverse from scratch (the reference that the incremental updates must match)."""
        self.shared_precision = np.linalg.inv(self._jittered_kernel(self.rows[self.shared]))
        self._changed()

    def _changed(self) -> None:
        self._changes += 1
        self._solver = None
        self._last_append = None

    def cross_covariance(self, row_sq_dist_space: np.ndarray, times: ArrayLike) -> np.ndarray:
        """Kernel between the rows and query points given their spatial squared distances.

        :param row_sq_dist_space: (n, Q) squared spatial distances between rows and query points
        :param times: (T,) query times
        :return: (n, T * Q) kernel values, time-major
        """
        times = np.asarray(times, dtype=float)
        d_time = (self.rows[:, 2:3] - times[None, :]) ** 2 / self.time_length_scale**2
        scaled = row_sq_dist_space[:, None, :] / self.space_length_scale**2 + d_time[:, :, None]
        return _matern32_in_place(scaled).reshape(self.n_rows, len(times) * row_sq_dist_space.shape[1])

    def _query_kernel(self, times: ArrayLike) -> np.ndarray:
        """:meth:`cross_covariance` at the query points, reusing the rows of the last call at an equal time.

        :param times: (T,) query times
        :return: (n, T * Q) kernel values, time-major
        """
        times = np.asarray(times, dtype=float)
        n_query = len(self.query_points)
        if len(times) == 1:  # at a time of the last call, with no row added or forgotten since: its block as it is
            t = float(times[0])
            last = self._query_kernels.get(t)
            if last is not None and last[0] == self._n_forgotten and len(last[1]) == self.n_rows:
                self._query_kernels = {t: last}
                return last[1]
        # The blocks of the last call stay readable (reused below): this call writes the other of two buffers.
        self._cross_buffer = 1 - self._cross_buffer
        cross = self._scratch.get(f"cross{self._cross_buffer}", (self.n_rows, len(times), n_query))
        kept: dict[float, tuple[int, np.ndarray]] = {}
        for i, t in enumerate(times.tolist()):
            first, block = self._query_kernels.get(t, (self._n_forgotten, cross[:0, 0]))
            reused = min(max(first + len(block) - self._n_forgotten, 0), self.n_rows)
            cross[:reused, i] = block[len(block) - reused :]
            scaled = np.add(
                self._row_query_scaled_sq_dist[reused:],
                (self.rows[reused:, 2:3] - t) ** 2 / self.time_length_scale**2,
                out=cross[reused:, i],
            )
            _matern32_in_place(scaled, self._scratch.get("decay", scaled.shape))
            kept[t] = (self._n_forgotten, cross[:, i])
        self._query_kernels = kept
        return cross.reshape(self.n_rows, len(times) * n_query)

    def predict_from_cross(self, cross: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of every target at query points, from :meth:`cross_covariance`.

        :return: mean (N, Q) and variance (N, Q)
        """
        mean, var, _ = self._current_solver().predict(cross, None, self._scratch)
        return mean, var

    def _current_solver(self) -> _Solver | _DenseSolver:
        if self._solver is None:
            self._solver = self._solver_of_leading(self.n_rows, self.shared_precision)
        return self._solver

    def _solver_of_leading(self, n_rows: int, precision: np.ndarray) -> _Solver | _DenseSolver:
        """The solver of the table's first ``n_rows`` rows, with ``precision`` the inverse of their shared rows."""
        if self.n_targets * n_rows**2 <= DENSE_SOLVER_MAX_ENTRIES:
            return _DenseSolver(self, n_rows)
        return _Solver(self, n_rows, precision)

    def predict_at_query_points(self, times: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance at the query points for each time in ``times``: (N, T * Q), time-major."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        mean, var, weights = self._current_solver().predict(self._query_kernel(times), None, self._scratch)
        n_query = len(self.query_points)
        kept = {} if weights is None else {t: weights[:, i * n_query : (i + 1) * n_query]
                                           for i, t in enumerate(times.tolist())}  # fmt: skip
        self._kept_weights = (self._changes, kept)
        return mean, var

    def predict_without_newest(self, n_rows: int, times: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_at_query_points` of the table without its newest ``n_rows`` rows: the posterior before
        they were added (the env's variance before a step's observations).

        Right after the :meth:`add` of those rows and a prediction at ``times`` this is cheap: the solver of the
        table before the append is kept, and the weights of its shared rows U follow from those after it (``u'``,
        over U and the appended shared rows B): ``P k_U = u'_U + P K_UB u'_B``, ``n_U x b x Q`` instead of
        ``n_U^2 x Q``. Otherwise the leading rows' inverse is formed from scratch.
        """
        if not 0 <= n_rows <= self.n_rows:
            raise ValueError(f"n_rows must be in [0, {self.n_rows}] (the table's rows), got {n_rows}")
        if n_rows == 0:
            return self.predict_at_query_points(times)
        times = np.atleast_1d(np.asarray(times, dtype=float))
        n_old = self.n_rows - n_rows
        cross = self._query_kernel(times)[:n_old]
        last = self._last_append
        if last is None or last.change != self._changes or last.n_added != n_rows:
            precision = np.linalg.inv(self._jittered_kernel(self.rows[:n_old][self.shared[:n_old]]))
            mean, var, _ = self._solver_of_leading(n_old, precision).predict(cross, None, self._scratch)
            return mean, var
        if last.solver is None:
            last.solver = self._solver_of_leading(n_old, last.precision)
        solver = last.solver
        change, kept = self._kept_weights
        if isinstance(solver, _DenseSolver) or change != self._changes or not all(t in kept for t in times.tolist()):
            mean, var, _ = solver.predict(cross, None, self._scratch)
            return mean, var
        n_query, n_shared = len(self.query_points), len(last.precision)
        weights = np.empty((n_shared, len(times) * n_query))
        for i, t in enumerate(times.tolist()):
            after, columns = kept[t], slice(i * n_query, (i + 1) * n_query)
            np.matmul(last.p_cross, after[n_shared:], out=weights[:, columns])
            weights[:, columns] += after[:n_shared]
        mean, var, _ = solver.predict(cross, weights, self._scratch)
        return mean, var

    def predict(self, xy: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of every target at points ``xy`` (Q, 2) at time ``t``."""
        return self.predict_from_cross(self.cross_covariance(self._sq_dist_to_points(xy), [t]))

    def _sq_dist_to_points(self, xy: np.ndarray) -> np.ndarray:
        """(n, Q) squared spatial distances between the rows and points ``xy`` (Q, 2)."""
        return sq_dist_xy(self.rows, np.asarray(xy, dtype=float))

    def variance_of_each_at(self, xy: np.ndarray, t: float) -> np.ndarray:
        """(N,) the posterior variance of target ``j`` at its own point ``xy[j]`` (xy: (N, 2)) at time ``t``."""
        _, var = self.predict(xy, t)
        return np.diagonal(var).copy()


class _Solver:
    """What every prediction from one state of the table shares: the shared rows' weights and per-target folds.

    For target j, with u = P k_U (k the kernel between the rows and a query point), its non-member shared rows D and
    its own rows H outside U: adding H to U (Schur complement ``S = K_HH + jitter I - K_HU P K_UH``, residual
    ``r = k_H - K_HU u``) and then dropping D (the inverse of the D block of the precision of U and H) give

        ``k_R^T K_RR^-1 k_R = k_U^T u - x^T B^-1 x``,  ``x = [u_D; r]``,  ``B = [[P_DD, -Y_DH], [-Y_DH^T, -S]]``,

    ``Y = P K_UH``. ``B`` is a block of one matrix over all dropped and extra rows (the Schur complement of all extra
    rows holds every ``S``), so each target gathers its own and one batched inverse gives every ``B^-1``. The mean is
    the same form with the observed values in place of one ``k``: ``c^T k_U - (B^-1 x(y))^T x``, ``c = P y_U``.

    :param beliefs: the table
    :param n_rows: the solver covers the table's first ``n_rows`` rows
    :param precision: the inverse jittered kernel matrix of their shared rows
    """

    def __init__(self, beliefs: TargetBeliefs, n_rows: int, precision: np.ndarray) -> None:
        member, values = beliefs.member[:, :n_rows], beliefs.values[:, :n_rows]
        is_shared = beliefs.shared[:n_rows]
        self.precision = precision
        self.shared = np.flatnonzero(is_shared)
        unshared = np.flatnonzero(~is_shared)
        owned = member[:, unshared].any(0)
        self.extra = unshared[owned]  # rows outside U that some target owns
        self.active = np.asarray(member.any(1))
        shared_member = member[:, self.shared]
        self.dropped = np.flatnonzero(~shared_member.all(0))  # positions in U that some target does not own
        self.coefficients = values[:, self.shared] @ precision  # (N, n_U): P y_U (values are 0 off the members)
        # Per target, its folded rows: dropped shared rows it does not own, then extra rows it owns (a target
        # without rows keeps the prior and folds nothing).
        folded = np.concatenate([~shared_member[:, self.dropped], member[:, self.extra]], axis=1) & self.active[:, None]
        self.index, mask = _padded(folded)
        # What one product with the shared rows' kernel k_U gives at each prediction: the mean's c^T k_U, and then
        # K_XU P k_U (for the extra rows' residuals) when there are folds.
        self.projection = self.coefficients
        if not self.index.shape[1]:
            return
        extra_kernel = beliefs._unshared_kernel[:n_rows, : len(unshared)][:, owned]  # (n, n_X): every row, X
        k_ux = extra_kernel[self.shared]
        p_k_ux = precision @ k_ux  # Y for every extra row
        schur = extra_kernel[self.extra]
        schur.flat[:: len(schur) + 1] += beliefs.jitter
        schur -= k_ux.T @ p_k_ux
        n_dropped, n_folded, width = len(self.dropped), len(self.dropped) + len(self.extra), self.index.shape[1]
        # B over every folded row, then ``width`` unit-variance dummies: a target's block gathered with its padding on
        # distinct dummies is invertible as it stands, and its inverse is zeroed there.
        joint = np.zeros((n_folded + width,) * 2)
        joint[:n_dropped, :n_dropped] = precision[self.dropped[:, None], self.dropped]
        np.negative(p_k_ux[self.dropped], out=joint[:n_dropped, n_dropped:n_folded])
        joint[n_dropped:n_folded, :n_dropped] = joint[:n_dropped, n_dropped:n_folded].T
        np.negative(schur, out=joint[n_dropped:n_folded, n_dropped:n_folded])
        joint[n_folded:, n_folded:].flat[:: width + 1] = 1.0
        gather = np.where(mask, self.index, n_folded + np.arange(width))
        pair = mask[:, :, None] & mask[:, None, :]
        self.fold = np.linalg.inv(joint[gather[:, :, None], gather[:, None, :]]) * pair  # (N, w, w): B^-1
        self.projection = np.concatenate([self.coefficients, p_k_ux.T])
        x_values = np.concatenate(
            [self.coefficients[:, self.dropped], values[:, self.extra] - self.coefficients @ k_ux], axis=1
        )
        own_x_values = x_values[np.arange(len(x_values))[:, None], self.index]
        self.fold_values = (self.fold @ own_x_values[:, :, None])[:, :, 0]  # (N, w): B^-1 x(y)

    def predict(
        self, cross: np.ndarray, u: np.ndarray | None, scratch: _Scratch
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mean and variance (N, Q) at the query points whose kernel with the rows is ``cross`` (n, Q), and the shared
        rows' weights ``u = P k_U`` (n_U, Q) at them.

        :param u: the weights if already known (else formed here)
        :param scratch: where the n_U x Q kernel of the shared rows is written
        """
        k_u = scratch.get("k_u", (len(self.shared), cross.shape[1]))
        np.take(cross, self.shared, axis=0, out=k_u, mode="clip")  # "clip": unbuffered (the indices are valid)
        u = self.precision @ k_u if u is None else u
        n_targets = len(self.active)
        projected = self.projection @ k_u
        mean = projected[:n_targets]
        var = np.empty((n_targets, cross.shape[1]))
        np.subtract(1.0, np.einsum("uq,uq->q", k_u, u), out=var[0])
        var[1:] = var[0]
        if self.index.shape[1]:
            n_dropped = len(self.dropped)
            x = np.empty((n_dropped + len(self.extra), cross.shape[1]))
            np.take(u, self.dropped, axis=0, out=x[:n_dropped], mode="clip")
            np.subtract(cross[self.extra], projected[n_targets:], out=x[n_dropped:])
            gathered = x[self.index]  # (N, width, Q)
            var += np.einsum("jwq,jwq->jq", gathered, self.fold @ gathered)
            mean -= (self.fold_values[:, None, :] @ gathered)[:, 0]
        mean[~self.active] = 0.0
        var[~self.active] = 1.0
        return mean, np.clip(var, 0.0, 1.0, out=var), u


class _DenseSolver:
    """Every target's own inverse kernel matrix, formed from scratch: the cheaper path for small tables.

    Target j's matrix covers all rows, with its non-member rows replaced by independent unit-variance dummies (zeroed
    after the inverse), so that all targets share one (N n, n) by (n, Q) product per prediction.

    :param beliefs: the table
    :param n_rows: the solver covers the table's first ``n_rows`` rows
    """

    def __init__(self, beliefs: TargetBeliefs, n_rows: int) -> None:
        member = beliefs.member[:, :n_rows]
        own = member[:, :, None] & member[:, None, :]
        blocks = np.where(own, beliefs._jittered_kernel(beliefs.rows[:n_rows]), 0.0)
        diagonal = np.arange(n_rows)
        blocks[:, diagonal, diagonal] += ~member
        self.precision = np.linalg.inv(blocks) * own  # (N, n, n)
        self.coefficients = (self.precision @ beliefs.values[:, :n_rows, None])[:, :, 0]  # (N, n): K_j^-1 y_j
        self.active = np.asarray(member.any(1))

    def predict(
        self, cross: np.ndarray, u: np.ndarray | None, scratch: _Scratch
    ) -> tuple[np.ndarray, np.ndarray, None]:
        """Mean and variance (N, Q) at the query points whose kernel with the rows is ``cross`` (n, Q), and None: the
        dense path has no shared weights.

        :param u: unused, and ``scratch`` too (the interface of ``_Solver.predict``)
        """
        n_targets, n_rows = self.precision.shape[:2]
        weighted = (self.precision.reshape(n_targets * n_rows, n_rows) @ cross).reshape(n_targets, n_rows, len(cross.T))
        var = 1.0 - np.einsum("jaq,aq->jq", weighted, cross)
        mean = self.coefficients @ cross
        var[~self.active] = 1.0
        return mean, np.clip(var, 0.0, 1.0, out=var), None


@dataclass
class _Append:
    """The table before the last :meth:`TargetBeliefs.add`, for :meth:`TargetBeliefs.predict_without_newest`.

    :param n_rows: its rows (the table's first ``n_rows``)
    :param n_added: the rows the append added
    :param precision: its shared rows' inverse jittered kernel matrix P
    :param p_cross: (n_U, b) ``P K_UB``, B the appended shared rows
    :param solver: its solver, if one was built (else built when needed)
    :param change: the table's change count right after the append (the append is the last change while equal)
    """

    n_rows: int
    n_added: int
    precision: np.ndarray
    p_cross: np.ndarray
    solver: _Solver | _DenseSolver | None
    change: int = -1


def _grown_unshared_kernel(
    kernel: np.ndarray, new_kernel: np.ndarray, old_shared: np.ndarray, new_unshared: np.ndarray
) -> np.ndarray:
    """The kernel between every row and the unshared rows (``TargetBeliefs._unshared_kernel``) after an append.

    :param kernel: (n, h) the one before it
    :param new_kernel: (n + b, b) every row's kernel with the b appended rows
    :param old_shared: (n,) which of the rows before it are shared
    :param new_unshared: (b,) which appended rows are not
    """
    n_old, n_unshared = kernel.shape[0], kernel.shape[1]
    grown = np.empty((len(new_kernel), n_unshared + int(new_unshared.sum())))
    grown[:n_old, :n_unshared] = kernel
    grown[n_old:, :n_unshared] = new_kernel[:n_old][~old_shared].T
    grown[:, n_unshared:] = new_kernel[:, new_unshared]
    return grown


def _padded(owned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``owned`` (N, m), the positions of its True entries padded with 0 to a common width, and a mask."""
    counts = owned.sum(1)
    width = int(counts.max()) if owned.size else 0
    mask = np.arange(width)[None, :] < counts[:, None]
    positions = np.zeros((len(owned), width), dtype=np.int64)
    positions[mask] = np.nonzero(owned)[1]
    return positions, mask


class _Scratch:
    """Reusable buffers for a prediction's large intermediates, by name.

    A fresh array of a few hundred kB costs page faults (glibc returns freed memory of that size to the system),
    which measured here as much as the arithmetic on it; these buffers grow and are kept instead.
    """

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """An uninitialised float array of ``shape`` that the next ``get`` of ``name`` overwrites."""
        size = math.prod(shape)
        buffer = self.buffers.get(name)
        if buffer is None or buffer.size < size:
            buffer = self.buffers[name] = np.empty(max(size, 2 * (0 if buffer is None else buffer.size)))
        return buffer[:size].reshape(shape)
