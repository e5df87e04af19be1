"""hevo.testing's fakes pass the public contracts, and the contracts catch what they promise to.

The second half runs each contract on a deliberately broken plugin and checks that the right
contract test fails: a contract that passes everything is no contract.
"""

from __future__ import annotations

from typing import Any

import pytest
from hevo.core import (
    Decision,
    Evaluation,
    Interface,
    PluginConfig,
    Selector,
    Simulator,
    TaskAgent,
)
from hevo.plugins.executors.local import LocalExecutor
from hevo.testing import (
    InterfaceContract,
    PluginCheckError,
    SimulatorContract,
    TaskAgentContract,
    check_plugin,
    decode_image_size,
    make_evaluation,
)
from hevo.testing.fakes import (
    FakeAgent,
    FakeInterface,
    FakeOptimizer,
    FakeSimulator,
    png_bytes,
)
from pydantic import Field


class TestFakeSimulator(SimulatorContract):
    heavy_modules = ("robosuite", "mujoco")

    @pytest.fixture
    def simulator(self) -> Simulator:
        return FakeSimulator()


class TestFakeInterface(InterfaceContract):
    @pytest.fixture
    def interface(self) -> Interface:
        return FakeInterface()

    @pytest.fixture
    def simulator(self) -> Simulator:
        return FakeSimulator()


class TestFakeAgent(TaskAgentContract):
    @pytest.fixture
    def agent(self) -> TaskAgent:
        return FakeAgent()


@pytest.mark.parametrize("cls", [FakeSimulator, FakeInterface, FakeAgent, FakeOptimizer,
                                 LocalExecutor])
def test_check_plugin_on_fakes_and_executor(cls: type) -> None:
    check_plugin(cls)


# --------------------------------------------------------------------------- check_plugin


class _Good(Selector):
    name = "good"

    class Config(PluginConfig):
        k: int = Field(1, ge=0, description="A knob.")

    def decide(self, champion: Evaluation, challenger: Evaluation) -> Decision:
        return Decision(promote=False, reason="never")


class Nested(PluginConfig):
    inner: int = 0


def _problems(cls: type, **kw: Any) -> str:
    with pytest.raises(PluginCheckError) as e:
        check_plugin(cls, **kw)
    assert isinstance(e.value, AssertionError)  # pytest shows it as a failure, not an error
    return str(e.value)


def test_check_plugin_accepts_a_good_plugin() -> None:
    check_plugin(_Good)
    check_plugin(_Good, config={"k": 3})


def test_check_plugin_needs_a_plugin_class() -> None:
    assert "not a subclass of a hevo plugin base" in _problems(dict)


def test_check_plugin_name() -> None:
    class NoName(_Good):
        name = ""

    class Dashed(_Good):
        name = "my-selector"

    assert "no `name`" in _problems(NoName)
    assert "not snake_case" in _problems(Dashed)


def test_check_plugin_config_rules() -> None:
    class Loose(_Good):
        class Config(PluginConfig):
            model_config = {"extra": "allow", "frozen": True}
            k: int = Field(1, description="A knob.")

    class Undescribed(_Good):
        class Config(PluginConfig):
            k: int = 1

    class DeepUndescribed(_Good):
        class Config(PluginConfig):
            sub: Nested = Field(Nested(), description="A nested block.")

    class NotPluginConfig(_Good):
        Config = dict  # type: ignore[assignment]

    assert "accepts unknown keys" in _problems(Loose)
    assert "Config.k has no description" in _problems(Undescribed)
    assert "Config.sub.inner has no description" in _problems(DeepUndescribed)
    assert "does not subclass hevo.core.PluginConfig" in _problems(NotPluginConfig)


def test_check_plugin_abstract_and_construction() -> None:
    class Half(Selector):
        name = "half"

    class BadInit(_Good):
        def __init__(self, config: PluginConfig | None = None) -> None:
            pass  # forgets super().__init__

    class Needs(_Good):
        class Config(PluginConfig):
            k: int = Field(description="Required knob.")

    assert "abstract method(s) not implemented: decide" in _problems(Half)
    assert "`.config` is not its Config" in _problems(BadInit)
    with pytest.raises(TypeError):  # hevo.core.Plugin is an abc.ABC: Selector.decide is enforced
        Half()
    check_plugin(Needs)  # required fields: construction is skipped without a config
    assert "failed" in _problems(Needs, config={"k": "x"})


def test_check_plugin_lists_every_problem_at_once() -> None:
    class Bad(Selector):
        name = "Bad-Name"

        class Config(PluginConfig):
            a: int = 0
            b: int = 0

    msg = _problems(Bad)
    assert msg.count("\n  - ") == 4  # abstract, name, a, b


# --------------------------------------------------------------------------- helpers


def test_make_evaluation() -> None:
    ev = make_evaluation([True, False, True], commit="c" * 40)
    assert ev.successes == 2 and ev.n == 3 and [r.case.key for r in ev.rollouts] == [
        "t:0", "t:1", "t:2"]
    with pytest.raises(ValueError):
        make_evaluation([True], cases=[])


def test_decode_image_size() -> None:
    import numpy as np

    assert decode_image_size(png_bytes(np.zeros((5, 7, 3), np.uint8))) == ("png", 7, 5)
    good = png_bytes(np.zeros((5, 7, 3), np.uint8))
    with pytest.raises(ValueError, match="CRC"):
        decode_image_size(good[:20] + bytes([good[20] ^ 1]) + good[21:])
    with pytest.raises(ValueError, match="not PNG or JPEG"):
        decode_image_size(b"GIF89a....")
    import io

    from PIL import Image as PILImage

    buf = io.BytesIO()
    PILImage.new("RGB", (9, 4)).save(buf, "JPEG")
    assert decode_image_size(buf.getvalue()) == ("jpeg", 9, 4)


# --------------------------------------------------------------------------- the contracts bite


def _run_contract(pytester: pytest.Pytester, body: str) -> pytest.RunResult:
    pytester.makepyfile(test_it=body)
    return pytester.runpytest_inprocess("-q", "-p", "no:cacheprovider")


pytest_plugins = ["pytester"]


def _failed(res: pytest.RunResult) -> set[str]:
    return {line.split()[1].split("::", 1)[1] for line in res.outlines
            if line.startswith("FAILED ")}


def test_selector_contract_catches_a_lying_settled(pytester: pytest.Pytester) -> None:
    res = _run_contract(pytester, '''
import pytest
from hevo.plugins.selectors import ChampionChallenger
from hevo.testing import SelectorContract

class Eager(ChampionChallenger):
    name = "eager"
    def settled(self, champion, partial, context=None):
        return True  # claims to know the verdict before any rollout

class Unchecked(ChampionChallenger):
    name = "unchecked"
    def decide(self, champion, challenger, context=None):
        from hevo.core import Decision
        return Decision(promote=challenger.successes > champion.successes, reason="more")

class TestEager(SelectorContract):
    @pytest.fixture
    def selector(self):
        return Eager()

class TestUnchecked(SelectorContract):
    @pytest.fixture
    def selector(self):
        return Unchecked()
''')
    res.assert_outcomes(passed=17, failed=3)
    failed = _failed(res)
    assert failed == {"TestEager::test_settled_never_contradicts_decide",
                      "TestUnchecked::test_requires_the_same_cases",
                      "TestUnchecked::test_infrastructure_errors_are_not_outcomes"}


def test_simulator_contract_catches_unseeded_and_heavy(pytester: pytest.Pytester) -> None:
    res = _run_contract(pytester, '''
import pytest
from hevo.testing import SimulatorContract
from hevo.testing.fakes import FakeSimulator, FakeScene
from hevo.core import Case

class Unseeded(FakeSimulator):
    name = "unseeded"
    def open(self, case):
        return FakeScene(Case(task=case.task, seed=0), self.TASKS)

class TestUnseeded(SimulatorContract):
    @pytest.fixture
    def simulator(self):
        return Unseeded()

class TestHeavy(SimulatorContract):
    heavy_modules = ("numpy",)   # the fakes import numpy at import time
    @pytest.fixture
    def simulator(self):
        return FakeSimulator()
''')
    failed = _failed(res)
    assert failed == {"TestUnseeded::test_seeds_differ", "TestHeavy::test_task_names_is_cheap"}


def test_interface_contract_catches_silent_clipping(pytester: pytest.Pytester) -> None:
    res = _run_contract(pytester, '''
import pytest
from hevo.testing import InterfaceContract
from hevo.testing.fakes import FakeControls, FakeInterface, FakeSimulator
from hevo.core import Pose

class Silent(FakeControls):
    def set_target(self, pose):
        lo, hi = self.scene.workspace()
        self._target = Pose(tuple(min(max(v, a), b) for v, a, b in zip(pose.pos, lo, hi)))
        return self._target           # forgets to report("target", ...)
    def object_points(self, name):
        return super().object_points("block")  # never raises for an unknown name

class SilentInterface(FakeInterface):
    name = "silent"
    def open(self, scene):
        return Silent(scene)

class TestSilent(InterfaceContract):
    @pytest.fixture
    def interface(self):
        return SilentInterface()
    @pytest.fixture
    def simulator(self):
        return FakeSimulator()
''')
    failed = _failed(res)
    assert failed == {"TestSilent::test_set_target_roundtrip",
                      "TestSilent::test_set_target_clips_to_workspace",
                      "TestSilent::test_objects_and_points"}


def test_task_agent_contract_catches_an_agent_that_ignores_done(pytester: pytest.Pytester
                                                                 ) -> None:
    res = _run_contract(pytester, '''
import pytest
from hevo.testing import TaskAgentContract
from hevo.testing.fakes import FakeAgent

class Stubborn(FakeAgent):
    name = "stubborn"
    def run(self, session):
        for _ in range(10):
            session.call("locate", {"name": "block"})

class TestStubborn(TaskAgentContract):
    @pytest.fixture
    def agent(self):
        return Stubborn()
''')
    failed = _failed(res)
    assert failed == {"TestStubborn::test_stops_when_the_episode_is_over"}
