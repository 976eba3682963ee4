"""``TargetBeliefs.predict_without_newest`` (the posterior before the last rows) against a fresh dense solve."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.gaussian_process.kernels import Matern

from compass_sb3.envs.belief import TargetBeliefs

LS, LT, JITTER = 0.1, 3.0, 1e-6
N_TARGETS = 8
TOL = 1e-9


def dense_prediction(rows, values, member, points, t):
    """Mean and variance (N, Q) of each target from a dense solve on its member ``rows`` (prior if none)."""
    kernel = Matern(length_scale=[LS, LS, LT], nu=1.5)
    queries = np.column_stack([points, np.full(len(points), t)])
    mean, var = np.zeros((N_TARGETS, len(points))), np.ones((N_TARGETS, len(points)))
    for j in range(N_TARGETS):
        own = member[j]
        if own.any():
            cross = kernel(rows[own], queries)
            solved = np.linalg.solve(kernel(rows[own]) + JITTER * np.eye(own.sum()),
                                     np.column_stack([values[j][own], cross]))  # fmt: skip
            mean[j], var[j] = cross.T @ solved[:, 0], 1.0 - (cross * solved[:, 1:]).sum(0)
    return mean, np.clip(var, 0.0, 1.0)


def batch(rng, t, n_samples):
    """Misses at ``n_samples`` places at time ``t`` (each detecting a target now and then), and one detection row
    per detected target: the shape of a step's rows (shared misses, dropped and extra rows)."""
    xy = rng.random((n_samples, 2))
    detected = rng.random((n_samples, N_TARGETS)) < 0.08
    seen = np.flatnonzero(detected.any(0))
    rows = np.column_stack([np.vstack([xy, rng.random((len(seen), 2))]), np.full(n_samples + len(seen), t)])
    member = np.zeros((N_TARGETS, len(rows)), dtype=bool)
    member[:, :n_samples] = ~detected.T
    member[seen, n_samples + np.arange(len(seen))] = True
    values = member * 0.0
    values[seen, n_samples + np.arange(len(seen))] = 1.0
    return rows, values, member


@pytest.mark.parametrize("predict_after_first", [True, False])
def test_posterior_without_the_newest_rows_is_the_posterior_before_them(predict_after_first):
    """Through the dense and the shared-rows solver, with and without the prediction after the append that the
    cheap path reuses, and across forgetting: a dense solve on the table without those rows, to 1e-9."""
    rng = np.random.default_rng(0)
    beliefs = TargetBeliefs(N_TARGETS, LS, LT, window=1.5, jitter=JITTER)
    nodes = rng.random((60, 2))
    beliefs.set_query_points(nodes)
    t = 0.0
    solvers = set()
    for _ in range(40):
        t += 0.1
        beliefs.forget_before(t - beliefs.window)
        n_kept = beliefs.n_rows
        before = (beliefs.rows.copy(), beliefs.values.copy(), beliefs.member.copy())
        beliefs.add(*batch(rng, t, int(rng.integers(1, 7))))
        if predict_after_first:
            beliefs.predict_at_query_points([t, t + 0.2])
        n_new = beliefs.n_rows - n_kept
        mean, var = beliefs.predict_without_newest(n_new, [t])
        want_mean, want_var = dense_prediction(*before, nodes, t)
        np.testing.assert_allclose(mean, want_mean, rtol=0, atol=TOL)
        np.testing.assert_allclose(var, want_var, rtol=0, atol=TOL)
        solvers.add(type(beliefs._last_append.solver).__name__)
    assert solvers == {"_DenseSolver", "_Solver"}  # the table grew past the dense path's size


def test_without_newest_after_another_change_and_without_rows():
    """After a forget that follows the append the leading rows' inverse is formed afresh; zero rows is the current
    posterior; more rows than the table holds are refused."""
    rng = np.random.default_rng(1)
    beliefs = TargetBeliefs(N_TARGETS, LS, LT, window=0.35, jitter=JITTER)
    nodes = rng.random((30, 2))
    beliefs.set_query_points(nodes)
    for step in range(1, 15):
        beliefs.add(*batch(rng, 0.1 * step, 5))
    beliefs.forget_before(1.4 - beliefs.window)
    n_new = int((beliefs.rows[:, 2] == beliefs.rows[-1, 2]).sum())
    kept = slice(0, beliefs.n_rows - n_new)
    got = beliefs.predict_without_newest(n_new, [1.45])
    want = dense_prediction(beliefs.rows[kept], beliefs.values[:, kept], beliefs.member[:, kept], nodes, 1.45)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=TOL)
    for g, w in zip(beliefs.predict_without_newest(0, [1.45]), beliefs.predict_at_query_points([1.45]), strict=True):
        np.testing.assert_array_equal(g, w)
    with pytest.raises(ValueError, match="n_rows"):
        beliefs.predict_without_newest(beliefs.n_rows + 1, [1.45])
