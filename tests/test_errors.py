import pytest
import torch

from sdeoc_torch import ValidationError
from sdeoc_torch._validation import as_box, as_states, check_int, check_positive


def test_validation_error_is_value_error():
    assert issubclass(ValidationError, ValueError)


@pytest.mark.parametrize(
    "box, msg",
    [([[1.0, -1.0]], "low < high"), ([[0.0, 0.0]], "low < high"), ([], "shape"), ([[0.0, float("inf")]], "finite")],
)
def test_as_box_rejects(box, msg):
    with pytest.raises(ValidationError, match=msg):
        as_box(box, name="box")


def test_as_box_pair_and_rows():
    assert as_box((-2, 3)).tolist() == [[-2.0, 3.0]]
    assert as_box([[-1, 1], [0, 2]], n=2).shape == (2, 2)
    with pytest.raises(ValidationError, match="n = 3"):
        as_box([[-1, 1], [0, 2]], n=3)


def test_as_states_rejects_bad_input():
    with pytest.raises(ValidationError, match="x0 contains NaN or inf in 1 of 2 rows"):
        as_states(torch.tensor([[0.0], [float("nan")]]), n=1, name="x0")
    with pytest.raises(ValidationError, match="shape"):
        as_states(torch.zeros(3), name="x")
    with pytest.raises(ValidationError, match="floating"):
        as_states(torch.zeros(3, 1, dtype=torch.long), name="x")
    with pytest.raises(ValidationError, match="columns"):
        as_states(torch.zeros(3, 2), n=1, name="x")
    with pytest.raises(ValidationError, match="empty"):
        as_states(torch.zeros(0, 2), name="x")


def test_scalar_checks():
    assert check_positive(2, "r") == 2.0
    for bad in (0, -1, float("nan"), "a"):
        with pytest.raises(ValidationError, match="r must be"):
            check_positive(bad, "r")
    assert check_int(5e3, "N") == 5000
    for bad in (0, 1.5, True, "3"):
        with pytest.raises(ValidationError, match="N must be"):
            check_int(bad, "N")
