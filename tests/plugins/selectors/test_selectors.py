"""The builtin selectors' decisions on hand-computed cases, and settled() against decide()."""

from __future__ import annotations

import itertools
from fractions import Fraction

import pytest
from hevo.core import Case, Evaluation, Selector
from hevo.plugins.selectors import (
    ChampionChallenger,
    PairedTest,
    Unconditional,
    paired_counts,
    sign_test_p,
)
from hevo.testing import make_evaluation
from hypothesis import given, settings
from hypothesis import strategies as st

A, B = "a" * 40, "b" * 40


def ev(outcomes: str, commit: str = A) -> Evaluation:
    """``ev("1101")``: one case per character, 1 = success."""
    return make_evaluation([c == "1" for c in outcomes], commit=commit)


def discordant(wins: int, losses: int, both: int = 0, neither: int = 0
               ) -> tuple[Evaluation, Evaluation]:
    """Champion/challenger pair with the given paired counts."""
    champ = "0" * wins + "1" * losses + "1" * both + "0" * neither
    chall = "1" * wins + "0" * losses + "1" * both + "0" * neither
    return ev(champ, A), ev(chall, B)


# --------------------------------------------------------------------------- champion_challenger


@pytest.mark.parametrize(("champ", "chall", "promote", "word"), [
    ("0000", "1000", True, "challenger 1/4 > champion 0/4"),
    ("1100", "1110", True, "> champion"),
    ("1100", "0011", False, "tie at 2/4"),      # same count, other cases: still a tie
    ("1111", "1111", False, "tie at 4/4"),
    ("0000", "0000", False, "tie at 0/4"),
    ("1110", "1100", False, "regression: challenger 2/4 < champion 3/4"),
    ("1", "0", False, "regression"),
])
def test_champion_challenger(champ: str, chall: str, promote: bool, word: str) -> None:
    d = ChampionChallenger().decide(ev(champ), ev(chall, B))
    assert d.promote is promote
    assert word in d.reason
    assert d.statistic["delta"] == chall.count("1") - champ.count("1")


def test_champion_challenger_needs_a_strict_win_by_one() -> None:
    # the paper's rule s' > s: one more success is enough, however large B is
    champ = "1" * 50 + "0" * 50
    chall = "1" * 51 + "0" * 49
    assert ChampionChallenger().decide(ev(champ), ev(chall, B)).promote


# --------------------------------------------------------------------------- unconditional


@pytest.mark.parametrize(("champ", "chall"), [("0000", "1111"), ("1111", "0000"), ("10", "10")])
def test_unconditional_always_promotes(champ: str, chall: str) -> None:
    d = Unconditional().decide(ev(champ), ev(chall, B))
    assert d.promote is True
    assert "unconditional" in d.reason
    assert d.statistic == {"champion": champ.count("1"), "challenger": chall.count("1")}


# --------------------------------------------------------------------------- paired_test


@pytest.mark.parametrize(("wins", "losses", "p", "promote"), [
    (5, 0, Fraction(1, 32), True),      # 0.03125 <= .05
    (4, 0, Fraction(1, 16), False),     # 0.0625
    (6, 1, Fraction(8, 128), False),    # P(X>=6 | n=7) = (7 + 1)/128 = 0.0625
    (7, 1, Fraction(9, 256), True),     # P(X>=7 | n=8) = (8 + 1)/256 ~ 0.0352
    (0, 0, Fraction(1), False),         # no discordant case: nothing to test
    (0, 3, Fraction(1), False),
    (3, 3, Fraction(42, 64), False),    # (20 + 15 + 6 + 1)/64
])
def test_paired_test_thresholds(wins: int, losses: int, p: Fraction, promote: bool) -> None:
    assert sign_test_p(wins, losses) == pytest.approx(float(p), abs=1e-12)
    # concordant cases (both succeed, both fail) do not change the test
    for both, neither in [(0, 0), (3, 2)]:
        champ, chall = discordant(wins, losses, both, neither)
        assert paired_counts(champ, chall) == (wins, losses)
        d = PairedTest().decide(champ, chall)
        assert d.promote is promote, d.reason
        assert d.statistic["wins"] == wins and d.statistic["losses"] == losses
        assert d.statistic["p"] == pytest.approx(float(p))
        assert d.statistic["alpha"] == 0.05
        assert ("<=" if promote else ">") in d.reason


def test_paired_test_alpha_is_the_threshold() -> None:
    champ, chall = discordant(4, 0)  # p = 1/16
    assert not PairedTest(PairedTest.Config(alpha=0.0624)).decide(champ, chall).promote
    assert PairedTest(PairedTest.Config(alpha=0.0625)).decide(champ, chall).promote


def test_paired_test_is_stricter_than_champion_challenger() -> None:
    champ, chall = discordant(3, 1)  # +2 successes, not significant
    assert ChampionChallenger().decide(champ, chall).promote
    assert not PairedTest().decide(champ, chall).promote


def test_paired_test_config_bounds() -> None:
    from pydantic import ValidationError

    for bad in (0, 1, -0.1, 2):
        with pytest.raises(ValidationError):
            PairedTest.Config(alpha=bad)


# --------------------------------------------------------------------------- shared rules

ALL: list[Selector] = [Unconditional(), ChampionChallenger(), PairedTest()]


@pytest.mark.parametrize("selector", ALL, ids=lambda s: s.name)
def test_different_case_sets_raise(selector: Selector) -> None:
    champ = make_evaluation([True, False], cases=[Case(task="lift", seed=0),
                                                  Case(task="lift", seed=1)])
    other = make_evaluation([True, False], commit=B, cases=[Case(task="lift", seed=0),
                                                            Case(task="lift", seed=2)])
    with pytest.raises(ValueError, match="different cases"):
        selector.decide(champ, other)
    with pytest.raises(ValueError, match="different cases"):
        selector.decide(champ, make_evaluation([True], commit=B))


# --------------------------------------------------------------------------- settled()




def _verdicts(selector: Selector, champ: list[bool], chall: list[bool], done: list[int]
              ) -> set[bool]:
    """Verdicts of decide() over every completion of the cases not in ``done``."""
    cases = [Case(task="t", seed=i) for i in range(len(champ))]
    champion = make_evaluation(champ, commit=A, cases=cases)
    left = [i for i in range(len(champ)) if i not in done]
    out = set()
    for bits in itertools.product([False, True], repeat=len(left)):
        full = list(chall)
        for i, b in zip(left, bits, strict=True):
            full[i] = b
        out.add(selector.decide(champion, make_evaluation(full, commit=B, cases=cases)).promote)
    return out


outcomes = st.integers(1, 8).flatmap(
    lambda n: st.tuples(st.lists(st.booleans(), min_size=n, max_size=n),
                        st.lists(st.booleans(), min_size=n, max_size=n),
                        st.permutations(list(range(n))), st.integers(0, n)))


@pytest.mark.parametrize("selector", [ChampionChallenger(), PairedTest(),
                                      PairedTest(PairedTest.Config(alpha=0.3))],
                         ids=["champion_challenger", "paired_test", "paired_test_0.3"])
@settings(max_examples=300, deadline=None)
@given(data=outcomes)
def test_settled_is_exact(selector: Selector, data: tuple[list[bool], list[bool], list[int], int]
                          ) -> None:
    """settled() is True exactly when every completion of the remaining cases gets one verdict
    (sound: the loop may stop early; complete: it stops as early as it could)."""
    champ, chall, order, k = data
    done = order[:k]
    cases = [Case(task="t", seed=i) for i in range(len(champ))]
    partial = make_evaluation([chall[i] for i in done], commit=B, cases=[cases[i] for i in done])
    champion = make_evaluation(champ, commit=A, cases=cases)
    settled = selector.settled(champion, partial, len(champ) - k)
    verdicts = _verdicts(selector, champ, chall, done)
    assert settled == (len(verdicts) == 1), (champ, chall, done, verdicts)
    if k == len(champ):
        assert settled  # nothing remains: the verdict is known


def test_unconditional_is_never_settled_early() -> None:
    # the default: it could stop at once, but the loop needs the challenger's evaluation anyway
    assert Unconditional().settled(ev("01"), ev("1", B), 1) is False
