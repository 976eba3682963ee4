"""Per-node feature history, average-pooled over time with stride ``s`` for the observation.

Frames are pooled in non-overlapping groups of ``stride`` consecutive steps counted from the start of the episode
(average pooling with kernel = stride = s). The newest group is the running average of the frames pushed into it
so far, so the pooled history covers between ``length - stride + 1`` and ``length`` frames. Completed groups never
change, so each step converts only the newest group to the observation dtype.
"""

from __future__ import annotations

import numpy as np

# Magnitudes below float16's smallest normal number are flushed to zero before the cast: numpy converts values
# that become float16 subnormals about 20 times slower than normal ones (measured), and they carry no information.
FLOAT16_TINY = np.float32(2.0**-14)


def to_dtype(array: np.ndarray, dtype: type) -> np.ndarray:
    """``array`` cast to ``dtype``, with float16 subnormals flushed to zero."""
    if dtype is np.float16:
        small = np.abs(array) < FLOAT16_TINY
        array = array.astype(np.float32)  # a copy, flushed in place
        array[small] = 0.0
    return array.astype(dtype)


class PooledHistory:
    """The pooled history of ``length // stride`` groups of per-node frames, newest group last.

    :param length: H, frames covered by a full history; ``stride`` must divide it
    :param stride: s, frames averaged into one group
    :param n_nodes: K, nodes per frame
    :param n_features: F, features per node
    :param dtype: dtype of the pooled groups (the observation's)
    """

    def __init__(self, length: int, stride: int, n_nodes: int, n_features: int, dtype: type = np.float32) -> None:
        self.length = length
        self.stride = stride
        self.dtype = dtype
        self.groups: np.ndarray = np.zeros((n_nodes, length // stride, n_features), dtype=dtype)
        self._group_sum = np.zeros((n_nodes, n_features), dtype=np.float32)
        self.reset()

    @property
    def n_groups(self) -> int:
        return self.length // self.stride

    def reset(self) -> None:
        self.groups[:] = 0
        self._group_sum[:] = 0.0
        self._in_group = 0
        self.n_filled = 0

    def push(self, frame: np.ndarray) -> None:
        """Add the newest frame (K, F)."""
        if self._in_group == self.stride or self.n_filled == 0:
            self.groups[:, :-1] = self.groups[:, 1:]
            self._group_sum[:] = 0.0
            self._in_group = 0
            self.n_filled = min(self.n_filled + 1, self.n_groups)
        self._group_sum += frame
        self._in_group += 1
        self.groups[:, -1] = to_dtype(self._group_sum / self._in_group, self.dtype)

    def pooled(self) -> tuple[np.ndarray, np.ndarray]:
        """A copy of the groups (K, H', F) and the mask (H',) int8 of groups that hold at least one frame."""
        mask = (np.arange(self.n_groups) >= self.n_groups - self.n_filled).astype(np.int8)
        return self.groups.copy(), mask
