"""core/stats.py against hand computations, exact enumerations and closed forms."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import pytest
from hevo.core.stats import (
    PairedCounts,
    SequentialDesign,
    binom_sf_half,
    case_probabilities,
    clopper_pearson,
    fixed_promote_probability,
    paired_difference_ci,
    rate_summary,
    sequential_looks,
    sign_test_critical,
    sign_test_p,
    sign_test_two_sided_p,
    wilson,
)
from hypothesis import given, settings
from hypothesis import strategies as st

Z = 1.959963984540054


# --------------------------------------------------------------------------- Wilson


def test_wilson_by_hand() -> None:
    # 0 of 20: the upper bound is z^2 / (n + z^2)
    assert wilson(0, 20) == pytest.approx((0.0, Z * Z / (20 + Z * Z)))
    assert wilson(0, 20).hi == pytest.approx(0.1611, abs=1e-4)
    # 10 of 20: symmetric about 1/2, (p + z^2/2n +- z sqrt(p q / n + z^2/4n^2)) / (1 + z^2/n)
    lo, hi = wilson(10, 20)
    half = Z * math.sqrt(0.25 / 20 + Z * Z / 1600) / (1 + Z * Z / 20)
    assert (lo, hi) == pytest.approx((0.5 - half, 0.5 + half))
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)
    assert wilson(20, 20).hi == 1.0 and wilson(0, 0) == (0.0, 1.0)


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 500), data=st.data())
def test_wilson_contains_the_rate_and_mirrors(n: int, data: st.DataObject) -> None:
    k = data.draw(st.integers(0, n))
    lo, hi = wilson(k, n)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    mlo, mhi = wilson(n - k, n)
    assert (mlo, mhi) == pytest.approx((1 - hi, 1 - lo), abs=1e-12)
    assert wilson(k, n, 0.99).lo <= lo and wilson(k, n, 0.99).hi >= hi


def test_wilson_refuses_non_counts() -> None:
    for bad in ((3, 2), (-1, 4), (1, -1)):
        with pytest.raises(ValueError):
            wilson(*bad)


def test_rate_summary_is_what_status_shows() -> None:
    s = rate_summary(4, 4, 20)
    assert s == {"n": 20, "n_run": 4, "successes": 4, "rate": 1.0,
                 "ci95": [round(wilson(4, 4).lo, 4), 1.0]}
    assert rate_summary(0, 0, 20)["rate"] is None and rate_summary(0, 0, 20)["ci95"] == [0, 1]


# --------------------------------------------------------------------------- exact intervals


def test_clopper_pearson_closed_forms() -> None:
    # k = 0 and k = n have closed forms: (alpha/2)^(1/n)
    assert clopper_pearson(0, 10).hi == pytest.approx(1 - 0.025 ** 0.1, abs=1e-9)
    assert clopper_pearson(10, 10).lo == pytest.approx(0.025 ** 0.1, abs=1e-9)
    lo, hi = clopper_pearson(5, 10)
    assert lo == pytest.approx(1 - hi, abs=1e-9)
    assert lo == pytest.approx(0.1871, abs=1e-4)  # the textbook value


def test_clopper_pearson_is_wider_than_wilson() -> None:
    for k, n in ((3, 10), (17, 40), (1, 7)):
        cl, ch = clopper_pearson(k, n)
        wl, wh = wilson(k, n)
        assert cl <= wl and ch >= wh


# --------------------------------------------------------------------------- sign test


@pytest.mark.parametrize(("wins", "losses", "p"), [
    (5, 0, Fraction(1, 32)), (4, 0, Fraction(1, 16)), (6, 1, Fraction(8, 128)),
    (7, 1, Fraction(9, 256)), (0, 0, Fraction(1)), (3, 3, Fraction(42, 64)),
])
def test_sign_test_by_hand(wins: int, losses: int, p: Fraction) -> None:
    assert sign_test_p(wins, losses) == pytest.approx(float(p), abs=1e-15)


def test_binomial_tail_is_exact_for_large_n() -> None:
    # the integer sum has no cancellation: P(X >= 500 | n = 1000) = 1/2 + C(1000,500)/2^1001
    exact = Fraction(1, 2) + Fraction(math.comb(1000, 500), 2**1001)
    assert binom_sf_half(500, 1000) == float(exact)
    assert binom_sf_half(0, 5) == 1.0 and binom_sf_half(6, 5) == 0.0


@settings(max_examples=200, deadline=None)
@given(d=st.integers(0, 300), alpha=st.sampled_from([0.01, 0.05, 0.1, 0.3]))
def test_sign_test_critical_is_the_first_significant_count(d: int, alpha: float) -> None:
    c = sign_test_critical(d, alpha)
    if d == 0:
        return
    assert c > d or sign_test_p(c, d - c) <= alpha
    assert c == 0 or sign_test_p(c - 1, d - c + 1) > alpha


def test_two_sided_mcnemar() -> None:
    assert sign_test_two_sided_p(5, 0) == pytest.approx(2 / 32)
    assert sign_test_two_sided_p(0, 5) == pytest.approx(2 / 32)
    assert sign_test_two_sided_p(3, 3) == 1.0


# --------------------------------------------------------------------------- paired interval


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 40), st.integers(0, 40), st.integers(0, 40), st.integers(0, 40))
def test_paired_interval_brackets_the_difference(a: int, b: int, c: int, d: int) -> None:
    pc = PairedCounts(a, b, c, d)
    if pc.n == 0:
        assert paired_difference_ci(pc) == (-1.0, 1.0)
        return
    lo, hi = paired_difference_ci(pc)
    assert -1.0 <= lo <= pc.difference <= hi <= 1.0
    # swapping the harnesses negates the interval
    mlo, mhi = paired_difference_ci(PairedCounts(a, c, b, d))
    assert (mlo, mhi) == pytest.approx((-hi, -lo), abs=1e-12)


def test_paired_interval_narrows_with_n() -> None:
    small = paired_difference_ci(PairedCounts(5, 4, 2, 9))
    big = paired_difference_ci(PairedCounts(50, 40, 20, 90))
    assert big.hi - big.lo < small.hi - small.lo
    assert big.lo > 0 > small.lo  # 40 vs 20 discordant of 200 is a real gain; 4 vs 2 is not


def test_paired_summary() -> None:
    s = PairedCounts(both=3, wins=5, losses=0, neither=2).summary()
    assert s["wins"] == 5 and s["losses"] == 0 and s["difference"] == 0.5
    assert s["p_one_sided"] == pytest.approx(1 / 32, abs=1e-6)


# --------------------------------------------------------------------------- planning


def test_case_probabilities() -> None:
    assert case_probabilities(0.5, 0.1) == pytest.approx((0.3, 0.2))
    pw, pl = case_probabilities(0.5, 0.1, concentration=5)
    # heterogeneous cases agree more often: fewer discordant cases for (nearly) the same gain
    assert pw + pl < 0.5
    assert pw - pl == pytest.approx(0.1, abs=2e-3)  # clipping at 1 takes a little of the gain
    assert case_probabilities(0.5, 0.1, concentration=1e5) == pytest.approx((0.3, 0.2), abs=1e-3)


def test_champion_challenger_false_promotions_closed_form() -> None:
    # independent cases at p = 1/2: P(S' > S) = (1 - C(2B, B) / 4^B) / 2, 47.2% at B = 100
    pw, pl = case_probabilities(0.5, 0.0)
    for b in (5, 20, 100):
        exact = (1 - math.comb(2 * b, b) / 4**b) / 2
        assert fixed_promote_probability("champion_challenger", b, pw, pl) == \
            pytest.approx(exact, abs=1e-9)
    assert fixed_promote_probability("champion_challenger", 100, pw, pl) == \
        pytest.approx(0.4718, abs=1e-4)


def test_paired_test_operating_characteristic_by_enumeration() -> None:
    # B = 6 cases, each win / loss / tie: sum the trinomial exactly
    pw, pl = 0.3, 0.2
    b, alpha = 6, 0.1
    total = 0.0
    for cells in itertools.product("wlt", repeat=b):
        w, l_ = cells.count("w"), cells.count("l")
        p = pw**w * pl**l_ * (1 - pw - pl) ** (b - w - l_)
        total += p * (w + l_ > 0 and sign_test_p(w, l_) <= alpha)
    assert fixed_promote_probability("paired_test", b, pw, pl, alpha) == \
        pytest.approx(total, abs=1e-12)
    assert fixed_promote_probability("unconditional", b, pw, pl) == 1.0


# --------------------------------------------------------------------------- sequential


def test_one_look_is_the_fixed_sign_test() -> None:
    design = SequentialDesign(alpha=0.05, block=1000, max_cases=60, futility=None)
    for d in (0, 7, 30, 60):
        (look,) = sequential_looks(design, [(60, d, 0)])
        assert look.threshold == (sign_test_critical(d, 0.05) if d else 1)


def _exact_promotion(design: SequentialDesign, pw: float, pl: float) -> float:
    """Promotion probability by enumerating every sequence of case outcomes."""
    total = 0.0
    pts = design.look_points()
    for cells in itertools.product((1, -1, 0), repeat=design.max_cases):
        p = math.prod(pw if c == 1 else pl if c == -1 else 1 - pw - pl for c in cells)
        looks = [(k, sum(x != 0 for x in cells[:k]), sum(x == 1 for x in cells[:k])) for k in pts]
        total += p * (sequential_looks(design, looks)[-1].verdict == "promote")
    return total


@pytest.mark.parametrize("spending", ["pocock", "obrien_fleming", "linear"])
def test_sequential_false_promotions_are_at_most_alpha(spending: str) -> None:
    """The bound holds for every discordance rate, exactly (not by simulation)."""
    design = SequentialDesign(alpha=0.2, block=2, max_cases=8, spending=spending,  # type: ignore[arg-type]
                              futility=None)
    worst = 0.0
    for disc in (0.1, 0.4, 0.7, 1.0):
        p = _exact_promotion(design, disc / 2, disc / 2)
        assert p <= 0.2 + 1e-12, (disc, p)
        worst = max(worst, p)
    assert worst > 0.1  # and it is not vacuous: the looks do spend most of it
    # a better challenger is promoted more often; futility only lowers the rate
    assert _exact_promotion(design, 0.6, 0.1) > worst
    with_fut = SequentialDesign(alpha=0.2, block=2, max_cases=8, spending=spending,  # type: ignore[arg-type]
                                futility=-0.5)
    assert _exact_promotion(with_fut, 0.25, 0.25) <= _exact_promotion(design, 0.25, 0.25) + 1e-12


def test_sequential_looks_stop_at_the_first_verdict() -> None:
    design = SequentialDesign(alpha=0.05, block=10, max_cases=40, futility=None)
    looks = sequential_looks(design, [(10, 10, 10), (20, 15, 15), (30, 20, 20)])
    assert [x.verdict for x in looks] == ["promote"]
    keep = sequential_looks(design, [(10, 2, 1), (20, 4, 2), (30, 6, 3), (40, 8, 4)])
    assert [x.verdict for x in keep] == ["open", "open", "open", "keep"]
    assert keep[-1].spent <= 0.05
    with pytest.raises(ValueError):
        sequential_looks(design, [(10, 5, 2), (10, 6, 3)])


def test_sequential_futility() -> None:
    design = SequentialDesign(alpha=0.05, block=10, max_cases=400, futility=-1.2)
    (look,) = sequential_looks(design, [(10, 10, 0)])
    assert look.verdict == "keep" and look.llr <= -1.2
