"""A fixed-length buffer of per-node feature frames, average-pooled over time for the observation."""

from __future__ import annotations

import numpy as np


class PooledHistory:
    """The last ``length`` frames, pooled in groups of ``stride`` consecutive frames, newest group last.

    A group averages only the frames that have been pushed; groups with none are reported as empty by the mask,
    so that the network can ignore history that does not exist yet (the start of an episode).

    :param length: number of frames kept (H)
    :param stride: frames per pooled group (s); must divide ``length``
    :param frame_shape: shape of one frame, e.g. (K, F)
    """

    def __init__(self, length: int, stride: int, frame_shape: tuple[int, ...]) -> None:
        self.length = length
        self.stride = stride
        self.frames = np.zeros((length, *frame_shape), dtype=np.float32)
        self.reset()

    @property
    def n_groups(self) -> int:
        return self.length // self.stride

    def reset(self) -> None:
        self.frames[:] = 0.0
        self.count = 0

    def push(self, frame: np.ndarray) -> None:
        """Append the newest frame, dropping the oldest when full."""
        self.frames[:-1] = self.frames[1:]
        self.frames[-1] = frame
        self.count = min(self.count + 1, self.length)

    def pooled(self) -> tuple[np.ndarray, np.ndarray]:
        """Pooled frames (H', *frame_shape) and the mask (H',) int8 of groups that hold at least one frame."""
        filled = (np.arange(self.length) >= self.length - self.count).reshape(self.n_groups, self.stride)
        grouped = self.frames.reshape(self.n_groups, self.stride, *self.frames.shape[1:])
        counts = filled.sum(1)
        weights = filled / np.maximum(counts, 1)[:, None]
        pooled = np.einsum("gs,gs...->g...", weights.astype(np.float32), grouped)
        return pooled, (counts > 0).astype(np.int8)
