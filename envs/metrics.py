"""The paper's evaluation metrics on a 40 x 40 grid (the authors' code; docs/design_notes.md).

The ground truth of a target is an isotropic Gaussian bump of width ``GROUND_TRUTH_SIGMA`` at its true position,
with peak 1 so that it lives on the scale of the GP's presence mean.

- Avg Unc: mean GP standard deviation over the grid cells within ``UNCERTAINTY_RADIUS`` of the true target.
- JSD: Jensen-Shannon divergence (natural log) between the normalised ground truth and the normalised GP mean
  clipped at zero (a mean that is zero everywhere counts as the uniform distribution).
- RMSE: root-mean-square difference of the GP mean and the ground truth over the grid.
Each is averaged over the targets. Visits (positive detections per target) are counted by the environment.
"""

from __future__ import annotations

import numpy as np

from compass_sb3.envs.belief import sq_dist_xy

GRID_SIZE = 40
GROUND_TRUTH_SIGMA = 0.1
UNCERTAINTY_RADIUS = 0.1


def metric_grid(size: int = GRID_SIZE) -> np.ndarray:
    """(size * size, 2) centres of the cells of a regular grid over the unit square, row-major with y as the row.

    The metrics' grid (``GRID_SIZE``) and the rendered uncertainty map (``rendering.MAP_RESOLUTION``) both use it.
    """
    centres = (np.arange(size) + 0.5) / size
    xx, yy = np.meshgrid(centres, centres, indexing="xy")
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


def ground_truth(grid: np.ndarray, target_positions: np.ndarray) -> np.ndarray:
    """(N, G) Gaussian bumps of peak 1 at the true target positions."""
    return _bumps(sq_dist_xy(target_positions, grid))


def _bumps(sq_dist: np.ndarray) -> np.ndarray:
    return np.exp(-sq_dist / (2 * GROUND_TRUTH_SIGMA**2))


def _normalise(weights: np.ndarray) -> np.ndarray:
    total = weights.sum(-1, keepdims=True)
    uniform = np.full_like(weights, 1.0 / weights.shape[-1])
    return np.where(total > 0, weights / np.where(total > 0, total, 1.0), uniform)


def jensen_shannon(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Jensen-Shannon divergence (natural log) between distributions along the last axis, in [0, ln 2]."""
    m = 0.5 * (p + q)
    safe_m = np.where(m > 0, m, 1.0)

    def kl(a: np.ndarray) -> np.ndarray:
        positive = a > 0
        return np.where(positive, a * np.log(np.where(positive, a, 1.0) / safe_m), 0.0).sum(-1)

    return 0.5 * kl(p) + 0.5 * kl(q)


def belief_metrics(
    grid: np.ndarray, target_positions: np.ndarray, mean: np.ndarray, std: np.ndarray
) -> dict[str, float]:
    """Avg Unc, JSD and RMSE of one belief snapshot.

    :param grid: (G, 2) cell centres
    :param target_positions: (N, 2) true positions
    :param mean: (N, G) GP mean on the grid
    :param std: (N, G) GP standard deviation on the grid
    """
    sq_dist = sq_dist_xy(target_positions, grid)
    truth = _bumps(sq_dist)
    near = sq_dist <= UNCERTAINTY_RADIUS**2
    unc = (std * near).sum(-1) / np.maximum(near.sum(-1), 1)
    jsd = jensen_shannon(_normalise(truth), _normalise(np.clip(mean, 0.0, None)))
    rmse = np.sqrt(((mean - truth) ** 2).mean(-1))
    return {"avg_unc": float(unc.mean()), "jsd": float(jsd.mean()), "rmse": float(rmse.mean())}
