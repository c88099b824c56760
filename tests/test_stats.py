"""``core.stats``: the Student t quantile against the printed table, and the paired
interval's coverage on seeded normal samples."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_console.core.stats import (
    mean_interval,
    paired,
    paired_percent,
    student_t_cdf,
    student_t_quantile,
)

# Two-sided 95 % critical values, t(0.975, df), as printed in statistics tables.
TABLE = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 9: 2.262, 10: 2.228, 19: 2.093,
         29: 2.045, 60: 2.000, 120: 1.980}  # fmt: skip


@pytest.mark.parametrize("df", sorted(TABLE))
def test_the_t_quantile_matches_the_table(df: int) -> None:
    assert student_t_quantile(0.975, df) == pytest.approx(TABLE[df], abs=6e-4)


def test_the_t_distribution_is_symmetric_and_tends_to_the_normal() -> None:
    assert student_t_cdf(0.0, 7) == pytest.approx(0.5)
    assert student_t_cdf(-1.3, 7) == pytest.approx(1.0 - student_t_cdf(1.3, 7))
    assert student_t_quantile(0.025, 12) == pytest.approx(-student_t_quantile(0.975, 12))
    assert student_t_quantile(0.975, 100_000) == pytest.approx(1.95996, abs=1e-4)


def test_the_interval_covers_the_true_mean_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(7)
    trials, n, true_mean = 4000, 10, 0.3
    covered = sum(
        (iv := mean_interval(rng.normal(true_mean, 2.0, n))).low <= true_mean <= iv.high
        for _ in range(trials)
    )
    # Binomial(4000, 0.95): sd 0.34 %; a z interval (1.96 instead of 2.262) gives ~92 %.
    assert 0.94 <= covered / trials <= 0.96


def test_a_paired_difference_pairs_the_values() -> None:
    base = np.array([10.0, 20.0, 30.0, 40.0])
    shifted = base + np.array([1.0, 1.2, 0.8, 1.0])
    iv = paired(shifted, base)
    assert iv.mean == pytest.approx(1.0)
    assert iv.excludes_zero  # the spread between sessions cancels out of the pairs
    assert not mean_interval(shifted - 25.0).excludes_zero
    with pytest.raises(ValueError, match="same shape"):
        paired(shifted[:3], base)
    with pytest.raises(ValueError, match="two values"):
        mean_interval(np.array([1.0]))


def test_the_paired_t_test_p_value() -> None:
    """t = 2.262 on 10 pairs is the two-sided 5 % point: p = 0.05."""
    d = np.array([-1.0, 1.0] * 5)  # mean 0, sd 1.054
    d = d + 2.262 * d.std(ddof=1) / np.sqrt(10)
    assert mean_interval(d).p == pytest.approx(0.05, abs=1e-4)
    assert mean_interval(np.zeros(4)).p == 1.0
    assert mean_interval(np.full(4, 0.5)).p == 0.0


def test_a_paired_difference_in_per_cent_of_the_baseline() -> None:
    """Each pair's difference over the baseline's mean (20), times 100: +5 %, +10 %,
    -5 %, +10 %; their mean and t interval."""
    baseline = np.array([18.0, 22.0, 20.0, 20.0])
    values = np.array([19.0, 24.0, 19.0, 22.0])
    iv = paired_percent(values, baseline)
    want = mean_interval(np.array([5.0, 10.0, -5.0, 10.0]))
    assert (iv.mean, iv.low, iv.high, iv.n) == pytest.approx((want.mean, want.low, want.high, 4))
    with pytest.raises(ValueError, match="same shape"):
        paired_percent(values, baseline[:3])
