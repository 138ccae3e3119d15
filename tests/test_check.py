import numpy as np
import pytest
import torch

from torchconic.check import ShapeError, check_shape


def test_shape_error_is_value_error():
    assert issubclass(ShapeError, ValueError)


@pytest.mark.parametrize(
    "shape, spec",
    [((3,), ["3"]), ((2, 3), ["2", "3"]), ((4, 3, 3), ["N", "3", "3"]), ((), [])],
)
def test_exact_shapes_pass(shape, spec, device, dtype):
    check_shape(torch.zeros(shape, device=device, dtype=dtype), spec, "x")


@pytest.mark.parametrize("shape", [(3, 3), (5, 3, 3), (2, 5, 3, 3), (1, 1, 1, 3, 3)])
def test_wildcard_accepts_any_leading_dims(shape, device):
    check_shape(torch.zeros(shape, device=device), ["*", "3", "3"], "rotation")


def test_wildcard_alone_accepts_everything():
    for shape in [(), (1,), (2, 3, 4)]:
        assert check_shape(torch.zeros(shape), ["*"], "x") == {}


def test_returns_bound_names():
    bound = check_shape(torch.zeros(2, 5, 4, 4), ["B", "E", "4", "4"], "q")
    assert bound == {"B": 2, "E": 5}


def test_wildcard_with_names_binds_trailing_dims():
    bound = check_shape(torch.zeros(7, 2, 5, 3), ["*", "B", "E", "3"], "x")
    assert bound == {"B": 2, "E": 5}


def test_equal_names_must_agree():
    assert check_shape(torch.zeros(3, 3), ["N", "N"], "square") == {"N": 3}
    with pytest.raises(ShapeError, match="square"):
        check_shape(torch.zeros(3, 4), ["N", "N"], "square")


@pytest.mark.parametrize(
    "shape, spec",
    [
        ((3, 3), ["3"]),  # rank too high
        ((3,), ["3", "3"]),  # rank too low
        ((3, 3), ["*", "3", "3", "3"]),  # too few dims for the tail
        ((2, 4), ["2", "3"]),  # wrong size
        ((5, 4), ["*", "3"]),  # wrong trailing size under wildcard
        ((4, 3, 2), ["*", "3", "3"]),
    ],
)
def test_wrong_rank_or_size_raises(shape, spec):
    with pytest.raises(ShapeError):
        check_shape(torch.zeros(shape), spec, "my_tensor")


def test_message_is_one_line_naming_tensor_and_shapes():
    with pytest.raises(ShapeError) as info:
        check_shape(torch.zeros(2, 4), ["*", "3"], "rotation vector")
    msg = str(info.value)
    assert "\n" not in msg
    assert "rotation vector" in msg
    assert "[2, 4]" in msg  # the actual shape
    assert "'3'" in msg  # the expected shape


def test_default_name():
    with pytest.raises(ShapeError, match="tensor"):
        check_shape(torch.zeros(2), ["3"])


@pytest.mark.parametrize("value", [np.zeros(3), [0.0, 0.0, 0.0], 3.0, None])
def test_non_tensor_raises(value):
    with pytest.raises(ShapeError) as info:
        check_shape(value, ["3"], "points")
    msg = str(info.value)
    assert "\n" not in msg and "points" in msg and "Tensor" in msg
