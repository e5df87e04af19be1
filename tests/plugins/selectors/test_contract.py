"""The builtin selectors pass the public SelectorContract that third-party selectors subclass."""

from __future__ import annotations

import pytest
from hevo.core import Selector
from hevo.plugins.selectors import ChampionChallenger, PairedTest, Unconditional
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
