"""The batched incremental GP (``TargetBeliefs``) against scikit-learn and against its own refit."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import Matern

from compass_sb3.envs.belief import TargetBeliefs, matern32

LS, LT, JITTER, WINDOW = 0.1, 0.4, 1e-6, 0.8
N_TARGETS = 4
TOL = 1e-6


def make_beliefs(n_targets: int = N_TARGETS) -> TargetBeliefs:
    return TargetBeliefs(n_targets, LS, LT, window=WINDOW, jitter=JITTER)


def random_batch(rng: np.random.Generator, t: float, n_targets: int = N_TARGETS, max_rows: int = 4):
    """A batch of 1..max_rows rows at random positions, times sorted in [t, t + 0.1], random members and values."""
    n = int(rng.integers(1, max_rows + 1))
    times = np.sort(t + rng.uniform(0.0, 0.1, n))
    rows = np.column_stack([rng.random((n, 2)), times])
    member = rng.random((n_targets, n)) < 0.6
    values = rng.random((n_targets, n))
    return rows, values, member


def sklearn_prediction(beliefs: TargetBeliefs, target: int, xy: np.ndarray, t: float):
    """Mean and std of target ``target`` from scikit-learn fitted on that target's member rows (prior if none)."""
    rows = beliefs.rows[beliefs.member[target]]
    if len(rows) == 0:
        return np.zeros(len(xy)), np.ones(len(xy))
    values = beliefs.values[target][beliefs.member[target]]
    gp = GaussianProcessRegressor(kernel=Matern(length_scale=[LS, LS, LT], nu=1.5), alpha=JITTER, optimizer=None)
    gp.fit(rows, values)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "predicted variances smaller than 0" at clipped points
        return gp.predict(np.column_stack([xy, np.full(len(xy), t)]), return_std=True)


def compare_with_sklearn(beliefs: TargetBeliefs, rng: np.random.Generator, t_now: float) -> None:
    times = [t_now, t_now + 0.2, t_now - 0.3]
    mean_q, var_q = beliefs.predict_at_query_points(times)
    n_query = len(beliefs.query_points)
    assert mean_q.shape == var_q.shape == (beliefs.n_targets, len(times) * n_query)
    mean_q = mean_q.reshape(beliefs.n_targets, len(times), n_query)  # time-major
    var_q = var_q.reshape(beliefs.n_targets, len(times), n_query)
    free_xy = rng.random((25, 2))
    free_t = t_now + rng.uniform(-0.5, 0.5)
    mean_f, var_f = beliefs.predict(free_xy, free_t)
    assert mean_f.shape == var_f.shape == (beliefs.n_targets, len(free_xy))
    own_xy = rng.random((beliefs.n_targets, 2))  # one point per target
    var_own = beliefs.variance_of_each_at(own_xy, free_t)
    assert var_own.shape == (beliefs.n_targets,)
    for j in range(beliefs.n_targets):
        for i, t in enumerate(times):
            mu, sd = sklearn_prediction(beliefs, j, beliefs.query_points, t)
            np.testing.assert_allclose(mean_q[j, i], mu, atol=TOL, rtol=0)
            np.testing.assert_allclose(np.sqrt(var_q[j, i]), sd, atol=TOL, rtol=0)
        mu, sd = sklearn_prediction(beliefs, j, free_xy, free_t)
        np.testing.assert_allclose(mean_f[j], mu, atol=TOL, rtol=0)
        np.testing.assert_allclose(np.sqrt(var_f[j]), sd, atol=TOL, rtol=0)
        _, sd_own = sklearn_prediction(beliefs, j, own_xy[j : j + 1], free_t)
        np.testing.assert_allclose(np.sqrt(var_own[j]), sd_own[0], atol=TOL, rtol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_sklearn_through_adds_and_forgets(seed):
    rng = np.random.default_rng(seed)
    beliefs = make_beliefs()
    beliefs.set_query_points(rng.random((30, 2)))
    t = 0.0
    n_forgets = n_compared = 0
    for step in range(40):
        rows, values, member = random_batch(rng, t)
        beliefs.add(rows, values, member)
        t = rows[-1, 2] + 0.01
        if rng.random() < 0.6:
            t_min = t - rng.uniform(0.3, 1.0)
            kept = beliefs.rows[beliefs.rows[:, 2] >= t_min]
            beliefs.forget_before(t_min)
            np.testing.assert_array_equal(beliefs.rows, kept)
            n_forgets += 1
        if step == 20:
            # New query points: the rows already in the table get their distances recomputed.
            beliefs.set_query_points(rng.random((20, 2)))
        if step % 8 == 7:
            compare_with_sklearn(beliefs, rng, t)
            n_compared += 1
    assert n_forgets > 5 and n_compared == 5
    assert 0 < beliefs.n_rows < 40  # some rows were forgotten, some remain


def test_forget_before_equals_never_having_seen_the_rows():
    rng = np.random.default_rng(3)
    beliefs = make_beliefs()
    batches, t = [], 0.0
    for _ in range(15):
        batch = random_batch(rng, t)
        batches.append(batch)
        beliefs.add(*batch)
        t = batch[0][-1, 2] + 0.05
    t_min = batches[6][0][0, 2]  # the first row of batch 6 and everything after it stays
    beliefs.forget_before(t_min)
    fresh = make_beliefs()
    for batch in batches[6:]:
        fresh.add(*batch)
    assert beliefs.n_rows == fresh.n_rows
    np.testing.assert_array_equal(beliefs.rows, fresh.rows)
    np.testing.assert_array_equal(beliefs.member, fresh.member)
    np.testing.assert_array_equal(beliefs.values, fresh.values)
    np.testing.assert_array_equal(beliefs.shared, fresh.shared)
    scale = np.abs(fresh.shared_precision).max()
    np.testing.assert_allclose(beliefs.shared_precision, fresh.shared_precision, atol=1e-8 * scale)
    xy = rng.random((40, 2))
    for got, want in zip(beliefs.predict(xy, t), fresh.predict(xy, t), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_forget_before_keeps_everything_when_nothing_is_old():
    rng = np.random.default_rng(4)
    beliefs = make_beliefs()
    beliefs.add(*random_batch(rng, 1.0))
    before = copy.deepcopy(beliefs)
    beliefs.forget_before(0.5)
    np.testing.assert_array_equal(beliefs.rows, before.rows)
    np.testing.assert_array_equal(beliefs.shared_precision, before.shared_precision)


def test_rows_forgotten_then_new_rows_match_sklearn():
    rng = np.random.default_rng(5)
    beliefs = make_beliefs()
    beliefs.set_query_points(rng.random((15, 2)))
    beliefs.add(*random_batch(rng, 0.0))
    beliefs.forget_before(10.0)  # everything
    assert beliefs.n_rows == 0
    assert beliefs.shared_precision.shape == (0, 0)
    for k in range(5):
        beliefs.add(*random_batch(rng, 10.0 + 0.2 * k))
    compare_with_sklearn(beliefs, rng, 11.0)


def test_incremental_precision_matches_refit_after_500_steps():
    rng = np.random.default_rng(6)
    beliefs = make_beliefs(3)
    t = 0.0
    for step in range(500):
        rows, values, member = random_batch(rng, t, n_targets=3, max_rows=3)
        beliefs.add(rows, values, member)
        t = rows[-1, 2] + rng.uniform(0.0, 0.05)
        beliefs.forget_before(t - WINDOW)
        # Every step: an error in the inverse lives only as long as the rows it concerns stay in the window.
        reference = np.linalg.inv(shared_covariance(beliefs))
        scale = max(1.0, np.abs(reference).max())
        np.testing.assert_allclose(beliefs.shared_precision, reference, rtol=0, atol=1e-8 * scale, err_msg=f"{step}")
    assert beliefs._updates > 500  # every add and every effective forget counts
    xy = rng.random((30, 2))
    mean, var = beliefs.predict(xy, t)
    incremental = beliefs.shared_precision.copy()
    beliefs.refit()
    scale = np.abs(beliefs.shared_precision).max()
    np.testing.assert_allclose(incremental, beliefs.shared_precision, rtol=0, atol=1e-8 * scale)
    mean_ref, var_ref = beliefs.predict(xy, t)
    np.testing.assert_allclose(mean, mean_ref, atol=1e-8)
    np.testing.assert_allclose(var, var_ref, atol=1e-8)


def shared_covariance(beliefs: TargetBeliefs) -> np.ndarray:
    """The jittered kernel matrix of the shared rows, from scikit-learn's Matern kernel."""
    rows = beliefs.rows[beliefs.shared]
    return Matern(length_scale=[LS, LS, LT], nu=1.5)(rows) + JITTER * np.eye(len(rows))


def test_shared_precision_inverts_the_shared_rows_covariance():
    """P (K_UU + jitter I) = I, U the rows that belong to at least half the targets."""
    rng = np.random.default_rng(7)
    beliefs = make_beliefs()
    t = 0.0
    for _ in range(12):
        batch = random_batch(rng, t)
        beliefs.add(*batch)
        t = batch[0][-1, 2] + 0.03
    np.testing.assert_array_equal(beliefs.shared, 2 * beliefs.member.sum(0) >= N_TARGETS)
    assert 0 < beliefs.shared.sum() < beliefs.n_rows  # both kinds of rows occur
    np.testing.assert_allclose(beliefs.shared_precision @ shared_covariance(beliefs), np.eye(beliefs.shared.sum()),
                               atol=1e-7)  # fmt: skip


def test_detection_like_tables_match_sklearn():
    """Tables shaped like the env's (misses shared by most targets, a few detection rows each) match scikit-learn."""
    rng = np.random.default_rng(15)
    beliefs = make_beliefs()
    beliefs.set_query_points(rng.random((25, 2)))
    t = 0.0
    for _ in range(20):
        n = int(rng.integers(1, 4))
        misses = np.column_stack([rng.random((n, 2)), np.full(n, t)])
        detected = rng.random((N_TARGETS, n)) < 0.15
        seen = np.flatnonzero(detected.any(1))
        hits = np.column_stack([rng.random((len(seen), 2)), np.full(len(seen), t)])
        member = np.zeros((N_TARGETS, n + len(seen)), dtype=bool)
        member[:, :n] = ~detected
        member[seen, n + np.arange(len(seen))] = True
        values = np.zeros(member.shape)
        values[seen, n + np.arange(len(seen))] = 1.0
        beliefs.add(np.vstack([misses, hits]), values, member)
        t += 0.05
        beliefs.forget_before(t - WINDOW)
    assert (~beliefs.shared).any() and (~beliefs.member[:, beliefs.shared]).any()  # both kinds of fold occur
    compare_with_sklearn(beliefs, rng, t)


def test_matern32_equals_sklearn_kernel():
    rng = np.random.default_rng(8)
    a = np.column_stack([rng.random((6, 2)), rng.random(6)])
    b = np.column_stack([rng.random((5, 2)), rng.random(5)])
    beliefs = make_beliefs()
    ours = matern32(beliefs.scaled_sq_dist(a, b))
    theirs = Matern(length_scale=[LS, LS, LT], nu=1.5)(a, b)
    np.testing.assert_allclose(ours, theirs, atol=1e-12)
    np.testing.assert_allclose(matern32(np.zeros(3)), 1.0)


def test_target_without_member_rows_keeps_the_prior():
    rng = np.random.default_rng(9)
    beliefs = make_beliefs()
    rows, values, member = random_batch(rng, 0.0, max_rows=4)
    member[2] = False
    member[0] = True
    beliefs.add(rows, values, member)
    mean, var = beliefs.predict(rows[:, :2], 0.0)
    np.testing.assert_array_equal(mean[2], 0.0)
    np.testing.assert_allclose(var[2], 1.0, atol=1e-12)
    # Target 0 observed every row: its variance at the rows (at the times of the rows) is about the jitter.
    beliefs_row_var = np.array([beliefs.predict(r[None, :2], r[2])[1][0, 0] for r in rows])
    assert np.all(beliefs_row_var < 1e-4)


def test_values_of_non_member_rows_are_ignored():
    rng = np.random.default_rng(10)
    rows, values, member = random_batch(rng, 0.0, max_rows=4)
    member[:, 0] = False
    a, b = make_beliefs(), make_beliefs()
    a.add(rows, values, member)
    other = values.copy()
    other[~member] = 123.0
    b.add(rows, other, member)
    xy = rng.random((10, 2))
    for got, want in zip(a.predict(xy, 0.05), b.predict(xy, 0.05), strict=True):
        np.testing.assert_array_equal(got, want)


# Regression: before 223a122 cross_covariance's reshape(0, -1) raised ValueError here.
@pytest.mark.parametrize("how", ["fresh", "after_reset", "all_forgotten"])
def test_no_rows_predicts_the_prior(how):
    rng = np.random.default_rng(11)
    beliefs = make_beliefs()
    beliefs.set_query_points(rng.random((7, 2)))
    if how != "fresh":
        beliefs.add(*random_batch(rng, 0.0))
        if how == "after_reset":
            beliefs.reset()
        else:
            beliefs.forget_before(5.0)
    assert beliefs.n_rows == 0
    mean, var = beliefs.predict(rng.random((5, 2)), 1.0)
    np.testing.assert_array_equal(mean, np.zeros((N_TARGETS, 5)))
    np.testing.assert_array_equal(var, np.ones((N_TARGETS, 5)))
    mean, var = beliefs.predict_at_query_points([1.0, 1.2])
    np.testing.assert_array_equal(mean, np.zeros((N_TARGETS, 14)))
    np.testing.assert_array_equal(var, np.ones((N_TARGETS, 14)))
    np.testing.assert_array_equal(beliefs.variance_of_each_at(rng.random((N_TARGETS, 2)), 1.0), np.ones(N_TARGETS))


def test_variance_stays_in_unit_interval():
    rng = np.random.default_rng(12)
    beliefs = make_beliefs()
    t = 0.0
    for _ in range(30):
        batch = random_batch(rng, t, max_rows=5)
        beliefs.add(*batch)
        t = batch[0][-1, 2] + 0.01
        beliefs.forget_before(t - WINDOW)
    # At random points, and exactly at the rows (where the variance is about the jitter and may round below 0).
    points = np.vstack([rng.random((200, 2)), beliefs.rows[:, :2]])
    for query_t in (beliefs.rows[-1, 2], t + 0.5, t - 2.0):
        _, var = beliefs.predict(points, query_t)
        assert np.all(var >= 0.0)
        assert np.all(var <= 1.0 + 1e-12)
    for row in beliefs.rows:
        _, var = beliefs.predict(row[None, :2], row[2])
        assert np.all((var >= 0.0) & (var <= 1.0 + 1e-12))


def test_add_of_no_rows_changes_nothing():
    rng = np.random.default_rng(14)
    beliefs = make_beliefs()
    beliefs.add(*random_batch(rng, 0.0))
    before = copy.deepcopy(beliefs)
    beliefs.add(np.empty((0, 3)), np.empty((N_TARGETS, 0)), np.empty((N_TARGETS, 0), dtype=bool))
    np.testing.assert_array_equal(beliefs.rows, before.rows)
    np.testing.assert_array_equal(beliefs.shared_precision, before.shared_precision)


def dense_prediction(beliefs: TargetBeliefs, times: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (N, T * Q) at the query points from one dense solve per target on its member rows."""
    xy = beliefs.query_points
    points = np.vstack([np.column_stack([xy, np.full(len(xy), t)]) for t in times])
    mean, var = np.zeros((beliefs.n_targets, len(points))), np.ones((beliefs.n_targets, len(points)))
    for j in range(beliefs.n_targets):
        own = beliefs.member[j]
        if own.any():
            rows = beliefs.rows[own]
            kernel = Matern(length_scale=[beliefs.space_length_scale] * 2 + [beliefs.time_length_scale], nu=1.5)
            cross = kernel(rows, points)
            solved = np.linalg.solve(kernel(rows) + beliefs.jitter * np.eye(len(rows)),
                                     np.column_stack([beliefs.values[j][own], cross]))  # fmt: skip
            mean[j], var[j] = cross.T @ solved[:, 0], 1.0 - (cross * solved[:, 1:]).sum(0)
    return mean, np.clip(var, 0.0, 1.0)


@pytest.mark.parametrize("n_nodes", [100, 400])
def test_calibrated_episode_tables_match_a_dense_solve(n_nodes):
    """Every step of a default (calibrated) episode (both solver paths, the kernel kept between predictions): 1e-9."""
    from compass_sb3.envs import persistent_monitoring_v0

    env = persistent_monitoring_v0.parallel_env(n_nodes=n_nodes)
    rng = np.random.default_rng(n_nodes)
    observations, _ = env.reset(seed=3)
    solvers = set()
    while env.agents:
        actions = {agent: int(rng.choice(np.flatnonzero(obs["action_mask"]))) for agent, obs in observations.items()}
        observations, *_ = env.step(actions)
        beliefs = env._belief
        times = [env.time, env.time + env.horizon]
        for got, want in zip(beliefs.predict_at_query_points(times), dense_prediction(beliefs, times), strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        solvers.add(type(beliefs._solver).__name__)
    assert solvers == {"_DenseSolver", "_Solver"}  # the table grew past the dense path's size
    assert (~beliefs.shared).any() and (~beliefs.member[:, beliefs.shared]).any()  # both kinds of fold occur


def test_kept_query_kernel_equals_a_fresh_one():
    """The kernel reused from the last prediction at an equal time, across adds and forgets, is the kernel."""
    rng = np.random.default_rng(16)
    beliefs = make_beliefs()
    beliefs.set_query_points(rng.random((12, 2)))
    t = 0.0
    for _ in range(25):
        rows, values, member = random_batch(rng, t)
        t = rows[-1, 2]
        beliefs.predict_at_query_points([t])
        beliefs.add(rows, values, member)
        beliefs.forget_before(t - WINDOW * rng.uniform(0.2, 1.0))
        kept = beliefs._query_kernel([t, t + 0.2])
        fresh = beliefs.cross_covariance(beliefs._sq_dist_to_points(beliefs.query_points), [t, t + 0.2])
        np.testing.assert_array_equal(kept, fresh)
        # At one time of the last call, nothing changed since: its block itself; then the other time, both buffers.
        n_query = len(beliefs.query_points)
        np.testing.assert_array_equal(beliefs._query_kernel([t]), fresh[:, :n_query])
        np.testing.assert_array_equal(beliefs._query_kernel([t + 0.2]), fresh[:, n_query:])
        np.testing.assert_array_equal(beliefs._query_kernel([t, t + 0.2]), fresh)
        t += 0.05
