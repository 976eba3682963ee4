"""The measurement message a robot broadcasts after every step: a versioned, fixed-layout binary record.

A robot's message holds what it measured in the step (its :class:`~compass_sb3.envs.observation.SensorReading`) and
where it stands, so that every teammate can record the same GP rows as the sender and place it on the graph
(docs/onboard.md, Message format). Version 1, little-endian, ``S`` samples, ``N`` targets, ``D`` detections:

======================  ===============================================================  ===================
field                   type                                                             bytes
======================  ===============================================================  ===================
version                 uint8, = 1 (first, so that any later layout can be told apart)   1
sender                  uint16, the robot's index m                                      2
step                    uint32, the decision step the measurements end (0: the start)    4
node                    uint16, the node where the sender stands at the step's end       2
n_targets               uint16, N                                                        2
n_samples               uint16, S                                                        2
samples                 S x (x, y, t) float64, in time order                             24 S
detections              S x ceil(N / 8) bytes: bit j of sample s's bytes (least          S ceil(N / 8)
                        significant bit first) is set when the sample detects target j
fixes                   D x (x, y) float64: each detected target's position, sample by   16 D
                        sample, target by target
======================  ===============================================================  ===================

So a message takes ``13 + S (24 + ceil(N / 8)) + 16 D`` bytes (:func:`message_size`). Positions and times travel as
float64 so that every robot records bit for bit the rows its sender recorded. :func:`decode` refuses anything that
is not exactly such a record with one ``ValueError``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from compass_sb3.envs.observation import SensorReading
from compass_sb3.validation import is_integer

VERSION = 1
# version, sender, step, node, n_targets, n_samples
HEADER = struct.Struct("<BHIHHH")
SAMPLE_BYTES = 3 * 8
FIX_BYTES = 2 * 8
MAX_UINT16 = 2**16 - 1
MAX_UINT32 = 2**32 - 1
# Where a position may lie: the mission area is the unit square (the env's nodes and targets lie in it), with one
# side of margin for a detector's fix near its edge; a position far beyond is corrupt.
POSITION_LIMITS = (-1.0, 2.0)


def reading_problem(reading: SensorReading) -> str | None:
    """What makes ``reading`` unfit to send or record, or None: fields that are not arrays, arrays whose shapes
    disagree, detections that are not bools, positions or times that are not finite, positions outside
    :data:`POSITION_LIMITS`, times that do not increase.

    :param reading: one robot's samples of a step
    """
    fields = {name: getattr(reading, name) for name in ("xy", "times", "detected", "target_xy")}
    not_arrays = [name for name, value in fields.items() if not isinstance(value, np.ndarray)]
    if not_arrays:
        return f"{not_arrays} must be numpy arrays"
    detected = reading.detected
    n_samples = len(reading.times) if reading.times.ndim == 1 else -1
    if n_samples < 0 or reading.xy.shape != (n_samples, 2) or detected.ndim != 2:
        return f"xy must be (S, 2) and times (S,), got {reading.xy.shape} and {reading.times.shape}"
    if detected.shape[0] != n_samples or reading.target_xy.shape != (*detected.shape, 2):
        return f"detected must be (S, N) and target_xy (S, N, 2), got {detected.shape} and {reading.target_xy.shape}"
    if detected.dtype != bool:
        return f"detected must be bool, got {detected.dtype}"
    positions = np.concatenate([reading.xy, reading.target_xy[detected]])
    if not (np.isfinite(positions).all() and np.isfinite(reading.times).all()):
        return "a position or time is not finite"
    low, high = POSITION_LIMITS
    if positions.size and not (low <= positions.min() and positions.max() <= high):
        return f"positions must lie in [{low}, {high}] (the unit square with a margin)"
    if np.any(np.diff(reading.times) <= 0):
        return "sample times do not increase"
    return None


def mask_bytes(n_targets: int) -> int:
    """Bytes of one sample's detections: one bit per target."""
    return (n_targets + 7) // 8


def message_size(n_samples: int, n_targets: int, n_detections: int) -> int:
    """Bytes of a message of ``n_samples`` samples, ``n_targets`` targets and ``n_detections`` detections."""
    return HEADER.size + n_samples * (SAMPLE_BYTES + mask_bytes(n_targets)) + n_detections * FIX_BYTES


@dataclass(frozen=True)
class MeasurementMessage:
    """What one robot tells its teammates after a step.

    :param sender: the robot's index m
    :param step: the decision step whose measurements these are (0: those at the start)
    :param node: the node where the robot stands at the step's end
    :param reading: its samples of the step
    """

    sender: int
    step: int
    node: int
    reading: SensorReading

    def problem(self) -> str | None:
        """What makes this message unfit to send or record, or None: a header field that is no integer of its
        type's range (:func:`reading_problem` for the reading)."""
        problem = reading_problem(self.reading)
        if problem is not None:
            return f"reading: {problem}"
        n_samples, n_targets = self.reading.detected.shape
        for name, value, high in (("sender", self.sender, MAX_UINT16), ("step", self.step, MAX_UINT32),
                                  ("node", self.node, MAX_UINT16), ("n_samples", n_samples, MAX_UINT16),
                                  ("n_targets", n_targets, MAX_UINT16)):  # fmt: skip
            if not (is_integer(value) and 0 <= value <= high):
                return f"{name} must be an integer in [0, {high}], got {value!r}"
        if n_targets == 0:
            return "n_targets must be in [1, 65535], got 0"
        return None

    def encode(self) -> bytes:
        """The version-1 record (module docstring); ``ValueError`` for a message unfit to send (:meth:`problem`)."""
        problem = self.problem()
        if problem is not None:
            raise ValueError(f"message {problem}")
        reading = self.reading
        n_samples, n_targets = reading.detected.shape
        samples = np.column_stack([reading.xy, reading.times]).astype("<f8")
        masks = np.packbits(reading.detected, axis=1, bitorder="little")
        fixes = reading.target_xy[reading.detected].astype("<f8")
        header = HEADER.pack(VERSION, self.sender, self.step, self.node, n_targets, n_samples)
        return header + samples.tobytes() + masks.tobytes() + fixes.tobytes()


def _malformed(reason: str) -> ValueError:
    return ValueError(f"malformed measurement message: {reason}")


def decode(data: bytes | bytearray | memoryview) -> MeasurementMessage:
    """The message of a version-1 record; one ``ValueError`` for any other bytes (short, long, another version,
    inconsistent counts, stray bits, non-finite or unordered values)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _malformed(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < HEADER.size:
        raise _malformed(f"{len(data)} bytes, shorter than the {HEADER.size}-byte header")
    version, sender, step, node, n_targets, n_samples = HEADER.unpack_from(data)
    if version != VERSION:
        raise ValueError(f"measurement message of version {version}: this decoder reads version {VERSION}")
    if n_targets == 0:
        raise _malformed("n_targets is 0")
    width = mask_bytes(n_targets)
    fixed = message_size(n_samples, n_targets, 0)
    if len(data) < fixed:
        raise _malformed(f"{len(data)} bytes, {n_samples} samples need {fixed}")
    start = HEADER.size
    samples = np.frombuffer(data, "<f8", 3 * n_samples, start).reshape(n_samples, 3)
    start += n_samples * SAMPLE_BYTES
    masks = np.frombuffer(data, np.uint8, n_samples * width, start).reshape(n_samples, width)
    bits = np.unpackbits(masks, axis=1, bitorder="little")
    if bits[:, n_targets:].any():
        raise _malformed(f"detection bits set beyond its {n_targets} targets")
    detected = bits[:, :n_targets].astype(bool)
    n_detections = int(detected.sum())
    if len(data) != message_size(n_samples, n_targets, n_detections):
        expected = message_size(n_samples, n_targets, n_detections)
        raise _malformed(f"{len(data)} bytes, its counts need {expected}")
    fixes = np.frombuffer(data, "<f8", 2 * n_detections, fixed).reshape(n_detections, 2)
    target_xy = np.zeros((n_samples, n_targets, 2))
    target_xy[detected] = fixes
    reading = SensorReading(samples[:, :2].astype(float), samples[:, 2].astype(float), detected, target_xy)
    problem = reading_problem(reading)
    if problem is not None:
        raise _malformed(problem)
    return MeasurementMessage(sender, step, node, reading)
