"""The released code's halving schedule at given iterations, and its stretched variant."""

import pytest

from ascore_train.train import lr_at, scaled_lr_at

N = 300_000


@pytest.mark.parametrize(
    ("iteration", "expected"),
    [
        (0, 1e-4),
        (99_999, 1e-4),
        (100_000, 5e-5),
        (149_999, 5e-5),
        (150_000, 2.5e-5),
        (199_999, 2.5e-5),
        (200_000, 1.25e-5),
        (250_000, 6.25e-6),
        (299_999, 6.25e-6),
    ],
)
def test_paper_schedule(iteration, expected):
    assert lr_at(iteration, N) == pytest.approx(expected, rel=1e-12)


def test_short_runs_follow_the_formula_literally():
    # N < 200k: c >= N - 2e5 from the start, k = floor((c + 2e5 - N) / 5e4) + 1.
    assert lr_at(0, 1000) == pytest.approx(1e-4 * 0.5**4)
    assert lr_at(0, 150_000) == pytest.approx(1e-4 * 0.5**2)


def test_scaled_schedule_equals_paper_at_300k_and_stretches():
    for c in range(0, N, 12_345):
        assert scaled_lr_at(c, N) == pytest.approx(lr_at(c, N))
    assert scaled_lr_at(0, 600) == 1e-4
    assert scaled_lr_at(199, 600) == 1e-4
    assert scaled_lr_at(200, 600) == pytest.approx(5e-5)
    assert scaled_lr_at(599, 600) == pytest.approx(6.25e-6)
    assert scaled_lr_at(0, 600, lr0=3e-4) == 3e-4
