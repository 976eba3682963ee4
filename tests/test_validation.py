"""The shared keyword predicates: what counts as an integer and as a real number, and the error they raise."""

import numpy as np
import pytest

from compass_sb3.validation import is_integer, is_real, require


@pytest.mark.parametrize("value", [0, -3, 7, np.int64(5), np.int32(-1)])
def test_integers(value):
    assert is_integer(value)


@pytest.mark.parametrize("value", [True, False, np.bool_(True), 1.0, "1", None, np.float64(2.0)])
def test_not_integers(value):
    assert not is_integer(value)


@pytest.mark.parametrize("value", [0, 2, -1.5, 1e-9, np.float32(0.5), np.int64(3)])
def test_real_numbers(value):
    assert is_real(value)


@pytest.mark.parametrize("value", [True, False, float("nan"), float("inf"), -np.inf, "0.5", None, 1j])
def test_not_real_numbers(value):
    assert not is_real(value)


def test_require_names_the_parameter_and_the_allowed_values():
    require("n", 3, True, "an integer >= 1")
    with pytest.raises(ValueError, match=r"^n must be an integer >= 1, got 0$"):
        require("n", 0, False, "an integer >= 1")
