"""The builtin selectors pass the public SelectorContract that third-party selectors subclass."""

from __future__ import annotations

import pytest
from hevo.core import Selector
from hevo.plugins.selectors import ChampionChallenger, PairedTest, Sequential, Unconditional
from hevo.testing import SelectorContract


class TestUnconditional(SelectorContract):
    @pytest.fixture
    def selector(self) -> Selector:
        return Unconditional()


class TestChampionChallenger(SelectorContract):
    @pytest.fixture
    def selector(self) -> Selector:
        return ChampionChallenger()


class TestPairedTest(SelectorContract):
    @pytest.fixture(params=[0.05, 0.2, 0.5])
    def selector(self, request: pytest.FixtureRequest) -> Selector:
        return PairedTest(PairedTest.Config(alpha=request.param))


class TestSequential(SelectorContract):
    @pytest.fixture(params=[{}, {"alpha": 0.3, "block": 2, "futility": None},
                            {"alpha": 0.2, "block": 1, "spending": "obrien_fleming"}],
                    ids=["default", "alpha0.3-block2", "alpha0.2-block1-obf"])
    def selector(self, request: pytest.FixtureRequest) -> Selector:
        return Sequential(Sequential.Config(**request.param))
