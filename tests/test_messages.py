"""The measurement message: it carries a robot's sensing bit for bit, in the size its layout states, and refuses
anything else with one ValueError."""

import struct

import numpy as np
import pytest
from conftest import make_env, masked_actions

from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.envs.observation import SensorReading
from compass_sb3.messages import HEADER, VERSION, MeasurementMessage, decode, mask_bytes, message_size

SETTINGS = (
    dict(sensing_radius=0.3),
    dict(sensing_radius=0.3, sampling="travel", sample_spacing=0.02),
    dict(sensing_radius=0.3, n_targets=9, **persistent_monitoring_v0.SHORT_MEMORY_REGIME),
    dict(sensing_radius=0.3, sampling="clock", sample_spacing=0.01, detection_position="agent"),
)


def episode_messages(seed=0, steps=6, **kwargs):
    """Every agent's message of the reset and of ``steps`` steps, with the reading it was made of."""
    env = make_env(**kwargs)
    rng = np.random.default_rng(seed)
    observations, _ = env.reset(seed=seed)
    result = []
    for _ in range(steps + 1):
        for m, reading in enumerate(env.sensor_readings().values()):
            result.append(MeasurementMessage(m, env.steps, int(env.agent_nodes[m]), reading))
        observations, *_ = env.step(masked_actions(rng, observations))
    return result


@pytest.mark.parametrize("kwargs", SETTINGS)
def test_round_trip_is_bit_for_bit_and_of_the_stated_size(kwargs):
    messages = episode_messages(**kwargs)
    assert sum(m.reading.detected.sum() for m in messages) > 0  # some detections travel
    for message in messages:
        data = message.encode()
        reading = message.reading
        assert data[0] == VERSION
        assert len(data) == message_size(reading.n_samples, reading.n_targets, int(reading.detected.sum()))
        decoded = decode(data)
        assert (decoded.sender, decoded.step, decoded.node) == (message.sender, message.step, message.node)
        assert decoded.reading.equals(reading)
        assert decoded.reading.xy.dtype == reading.xy.dtype == np.float64


def test_size_formula_at_the_default_setting():
    # one sample per step, N = 8: 13 header bytes, 24 for (x, y, t), 1 for the detections, 16 per detection
    assert message_size(1, 8, 0) == 38
    assert message_size(1, 8, 2) == 70
    assert mask_bytes(8) == 1 and mask_bytes(9) == 2 and mask_bytes(256) == 32
    assert HEADER.size == 13


def test_an_empty_reading_travels():
    message = MeasurementMessage(2, 7, 11, SensorReading.empty(3))
    data = message.encode()
    assert len(data) == HEADER.size
    decoded = decode(data)
    assert decoded.reading.n_samples == 0 and decoded.reading.n_targets == 3 and decoded.node == 11


def one_message() -> bytes:
    for message in episode_messages(sensing_radius=0.5, sampling="clock", sample_spacing=0.02):
        if message.reading.n_samples >= 2 and message.reading.detected.any():
            return message.encode()
    raise AssertionError("no message with two samples and a detection")


def replaced(data: bytes, offset: int, packed: bytes) -> bytes:
    return data[:offset] + packed + data[offset + len(packed) :]


def malformed_messages():
    data = one_message()
    _, _, _, _, n_targets, n_samples = HEADER.unpack_from(data)
    masks_at = HEADER.size + 24 * n_samples
    yield "empty", b""
    yield "header only, cut", data[: HEADER.size - 1]
    yield "one byte short", data[:-1]
    yield "one byte long", data + b"\0"
    yield "version 0", replaced(data, 0, b"\x00")
    yield "version 2", replaced(data, 0, b"\x02")
    yield "no targets", replaced(data, 9, struct.pack("<H", 0))
    yield "more samples than bytes", replaced(data, 11, struct.pack("<H", n_samples + 5))
    yield "a stray detection bit", replaced(data, masks_at, bytes([data[masks_at] | 0x80]))  # N = 4 < 8
    yield "a time not finite", replaced(data, HEADER.size + 16, struct.pack("<d", np.nan))
    yield "times out of order", replaced(data, HEADER.size + 24 + 16, struct.pack("<d", -1.0))
    yield "a position far off the map", replaced(data, HEADER.size, struct.pack("<d", 1e300))
    yield "not bytes", "a string"
    assert n_targets == 4


@pytest.mark.parametrize("name,data", list(malformed_messages()), ids=[n for n, _ in malformed_messages()])
def test_malformed_or_foreign_messages_raise_one_value_error(name, data):
    with pytest.raises(ValueError, match="measurement message") as error:
        decode(data)
    assert "\n" not in str(error.value)


def test_every_truncation_is_refused():
    data = one_message()
    for length in range(len(data)):
        with pytest.raises(ValueError, match="measurement message"):
            decode(data[:length])


def test_fields_outside_their_types_are_refused_when_encoding():
    reading = SensorReading.empty(2)
    for kwargs in (dict(sender=-1), dict(sender=2**16), dict(step=2**32), dict(node=2**16)):
        fields = {"sender": 0, "step": 0, "node": 0, **kwargs}
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            MeasurementMessage(reading=reading, **fields).encode()
    with pytest.raises(ValueError, match="n_targets"):
        MeasurementMessage(0, 0, 0, SensorReading.empty(0)).encode()


def test_readings_teammates_would_refuse_are_refused_when_encoding():
    detected = np.array([[True], [False]])
    fixes = np.array([[[0.5, 0.5]], [[0.0, 0.0]]])  # zero where not detected
    good = SensorReading(np.array([[0.1, 0.2], [0.3, 0.4]]), np.array([1.0, 1.1]), detected, fixes)
    assert decode(MeasurementMessage(0, 0, 0, good).encode()).reading.equals(good)
    bad = {
        "a position or time is not finite": SensorReading(np.array([[np.nan, 0.2], [0.3, 0.4]]), good.times,
                                                          detected, good.target_xy),
        r"positions must lie in \[-1.0, 2.0\]": SensorReading(good.xy, good.times, detected, 10 * fixes),
        "sample times do not increase": SensorReading(good.xy, np.array([1.1, 1.0]), detected, good.target_xy),
        "xy must be": SensorReading(good.xy, good.times[:1], detected, good.target_xy),
        "detected must be bool": SensorReading(good.xy, good.times, detected.astype(float), good.target_xy),
    }  # fmt: skip
    for match, reading in bad.items():
        with pytest.raises(ValueError, match=f"^message reading: {match}"):
            MeasurementMessage(0, 0, 0, reading).encode()
