"""hevo's own executors and optimizers under the contracts that third-party ones reuse."""

from __future__ import annotations

import pytest
from hevo.core import Optimizer
from hevo.core.contracts import Executor
from hevo.plugins.executors.local import LocalExecutor
from hevo.plugins.optimizers.mutate import MutateOptimizer
from hevo.testing.fakes import FakeOptimizer
from hevo.testing.plugin_contracts import ExecutorContract, OptimizerContract

pytestmark = pytest.mark.timeout(300)


class TestLocalExecutor(ExecutorContract):
    @pytest.fixture
    def executor(self) -> Executor:
        return LocalExecutor(LocalExecutor.Config(workers=2, grace_s=0))


class TestMutateOptimizer(OptimizerContract):
    harness = "baseline"  # its catalogue edits the shipped baseline's guide and parameters

    @pytest.fixture
    def optimizer(self) -> Optimizer:
        return MutateOptimizer(MutateOptimizer.Config())


class TestFakeOptimizer(OptimizerContract):
    @pytest.fixture
    def optimizer(self) -> Optimizer:
        return FakeOptimizer(FakeOptimizer.Config())


def test_the_contracts_are_published() -> None:
    import hevo.testing as t

    assert t.ExecutorContract is ExecutorContract and t.OptimizerContract is OptimizerContract
    assert all(isinstance(getattr(t, n), type) for n in ("ExecutorContract", "OptimizerContract"))
