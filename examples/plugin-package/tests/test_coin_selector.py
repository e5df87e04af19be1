"""hevo-coin-selector's tests: hevo's public contract for selectors, and its own behaviour."""

from __future__ import annotations

import pytest
from hevo.core import Selector
from hevo.testing import SelectorContract, check_plugin, make_evaluation
from hevo_coin_selector import CoinSelector


class TestCoinSelector(SelectorContract):
    """Every test of hevo.testing.SelectorContract, run on CoinSelector with three configs."""

    @pytest.fixture(params=[0.0, 0.5, 1.0])
    def selector(self, request: pytest.FixtureRequest) -> Selector:
        return CoinSelector(CoinSelector.Config(p=request.param, seed=3))


def test_check_plugin() -> None:
    check_plugin(CoinSelector)
    check_plugin(CoinSelector, config={"p": 0.25, "seed": 1})


def test_p_bounds_the_promotion_rate() -> None:
    champion = make_evaluation([True, False, True], commit="a" * 40)
    always = CoinSelector(CoinSelector.Config(p=1.0))
    never = CoinSelector(CoinSelector.Config(p=0.0))
    half = CoinSelector(CoinSelector.Config(p=0.5))
    promoted = 0
    for i in range(200):
        challenger = make_evaluation([False, False, False], commit=f"{i:040x}")
        assert always.decide(champion, challenger).promote  # a regression, promoted anyway
        assert not never.decide(champion, challenger).promote
        promoted += half.decide(champion, challenger).promote
    assert 60 < promoted < 140


def test_registered_through_the_hook() -> None:
    import hevo_coin_selector

    assert hevo_coin_selector.hevo_register_selectors() == [CoinSelector]
