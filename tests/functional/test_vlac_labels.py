"""vlac_pair_labels against the VLAC labelling c = 100 * dt / (T - i) (paper, App. A)."""

import pytest
import torch

from rts_torchrl.functional import accumulate_progress, vlac_pair_labels


def test_hand_values():
    T = 100
    first = torch.tensor([0, 50, 90, 10, 60, 40, 100, 0])
    second = torch.tensor([10, 60, 100, 0, 50, 40, 100, 100])
    # forward: dt / (T - i); reversed: minus the forward label; static: 0; (0, T): all the work
    expected = torch.tensor([10 / 100, 10 / 50, 10 / 10, -10 / 100, -10 / 50, 0.0, 0.0, 1.0]) * 100
    torch.testing.assert_close(vlac_pair_labels(first, second, T), expected)


def test_reversed_pair_is_the_negative_and_range():
    T = torch.tensor(37)
    i, j = torch.meshgrid(torch.arange(38), torch.arange(38), indexing="ij")
    c = vlac_pair_labels(i, j, T)
    torch.testing.assert_close(c, -c.T)
    assert c.abs().max() <= 100.0
    assert (c.diagonal() == 0).all()
    assert (c[j > i] > 0).all() and (c[j < i] < 0).all()


def test_forward_labels_accumulate_to_the_time_fraction():
    # along a demonstration, the accumulation rule turns the labels into v_t = 100 t / T
    T = 221
    steps = torch.tensor(list(range(0, T, 10)) + [T])
    c = vlac_pair_labels(steps[:-1], steps[1:], T)
    v = accumulate_progress(c.double())
    torch.testing.assert_close(v, 100.0 * steps.double() / T)


def test_per_pair_lengths_broadcast():
    c = vlac_pair_labels(torch.tensor([0, 0]), torch.tensor([5, 5]), torch.tensor([10, 20]))
    torch.testing.assert_close(c, torch.tensor([50.0, 25.0]))


@pytest.mark.parametrize(
    "first, second, length",
    [([0], [11], 10), ([-1], [3], 10), ([0], [0], 0)],
    ids=["past-the-end", "negative", "empty-episode"],
)
def test_rejects_bad_indices(first, second, length):
    with pytest.raises(ValueError, match="vlac_pair_labels"):
        vlac_pair_labels(torch.tensor(first), torch.tensor(second), length)
