"""The robosuite family's base (hevo.plugins.simulators.robosuite_family): the env cache, the
`open` template's hook order, the shared config and the one unknown-task message; a minimal
member built only from the public names passes the simulator contract on real robosuite."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from typing import Any, ClassVar

import pytest
from hevo.core import Case, HevoError, PluginConfig, unknown_task
from hevo.plugins.simulators.libero import LiberoSimulator
from hevo.plugins.simulators.robocasa import RobocasaSimulator
from hevo.plugins.simulators.robosuite import RobosuiteSimulator
from hevo.plugins.simulators.robosuite_family import (
    EnvCache,
    RobosuiteFamilyConfig,
    RobosuiteFamilySimulator,
    RobosuiteScene,
    RobosuiteTask,
    make_env,
    quiet_robosuite,
)
from hevo.testing.contracts import SimulatorContract

MEMBERS = (RobosuiteSimulator, LiberoSimulator, RobocasaSimulator)


class FakeEnv:
    def __init__(self, name: str, log: list[str]) -> None:
        self.name, self.log = name, log

    def close(self) -> None:
        self.log.append(f"close {self.name}")


# ------------------------------------------------------------------ cheap (no robosuite)


def test_the_family_module_imports_nothing_heavy() -> None:
    code = ("import sys\nfrom hevo.plugins.simulators import robosuite_family\n"
            "print([m for m in ('robosuite', 'mujoco', 'numpy') if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_env_cache_builds_once_and_closes_the_least_recently_used() -> None:
    log: list[str] = []
    cache = EnvCache(limit=2)

    def build(name: str) -> Any:
        log.append(f"build {name}")
        return FakeEnv(name, log)

    a = cache.get("a", lambda: build("a"))
    assert cache.get("a", lambda: build("a")) is a
    cache.get("b", lambda: build("b"))
    cache.get("a", lambda: build("a"))  # a is now the most recently used
    cache.get("c", lambda: build("c"))
    assert log == ["build a", "build b", "close b", "build c"]
    assert len(cache) == 2
    cache.close()
    assert sorted(log[4:]) == ["close a", "close c"] and len(cache) == 0


def test_env_cache_keeps_nothing_a_failed_build_left() -> None:
    cache = EnvCache()

    def fail() -> Any:
        raise HevoError("no camera")

    with pytest.raises(HevoError):
        cache.get("a", fail)
    assert len(cache) == 0


def test_a_new_epoch_ends_the_previous_one() -> None:
    cache = EnvCache()
    first = cache.new_epoch("lift")
    mine = first()
    second = cache.new_epoch("lift")
    assert first() != mine and second() == first()
    other = cache.new_epoch("stack")
    assert other() == 1
    cache.close()
    assert first() == 0  # every scene is closed with its simulator


class Recording(RobosuiteFamilySimulator):
    """A member whose hooks record the order `open` calls them in (no physics)."""

    name: ClassVar[str] = "recording"

    class Config(RobosuiteFamilyConfig):
        pass

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self.log: list[str] = []

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        return ["lift", "stack"]

    def build_env(self, task: str) -> Any:
        self.log.append(f"build {task}")
        return FakeEnv(task, self.log)

    def check_case(self, env: Any, case: Case) -> None:
        self.log.append("check")
        if case.seed == 99:
            raise HevoError("seed 99 is refused")

    def reset_env(self, env: Any, case: Case) -> None:
        self.log.append(f"reset {case.seed}")

    def scene_task(self, env: Any, case: Case) -> RobosuiteTask:
        self.log.append("task")
        return RobosuiteTask(env_name=case.task, instruction="", objects=(),
                             bodies=lambda env: {}, workspace=((0, 0, 0), (1, 1, 1)))

    def make_scene(self, env: Any, case: Case, task: RobosuiteTask, epoch: Any) -> Any:
        self.log.append(f"scene {epoch()}")
        return env

    def settle(self, scene: Any) -> None:
        self.log.append("settle")


def test_open_calls_the_hooks_in_order() -> None:
    sim = Recording()
    sim.open(Case(task="lift", seed=3))
    sim.open(Case(task="lift", seed=4))
    assert sim.log == ["build lift", "check", "reset 3", "task", "scene 1", "settle",
                       "check", "reset 4", "task", "scene 2", "settle"]


def test_a_refused_case_leaves_the_epoch_alone() -> None:
    sim = Recording()
    sim.open(Case(task="lift", seed=0))
    reader = sim.envs.new_epoch("stack")
    with pytest.raises(HevoError, match="seed 99 is refused"):
        sim.open(Case(task="stack", seed=99))
    assert reader() == 1 and "reset 99" not in sim.log


def test_an_unknown_task_is_refused_before_anything_is_built() -> None:
    sim = Recording()
    with pytest.raises(HevoError, match=r"unknown recording task 'lfit'\. Did you mean 'lift'\? "
                                        r"Available: lift, stack$"):
        sim.open(Case(task="lfit", seed=0))
    assert sim.log == []


def test_the_base_is_abstract() -> None:
    with pytest.raises(TypeError):
        RobosuiteFamilySimulator()  # type: ignore[abstract]


def test_unknown_task_shapes_the_list() -> None:
    names = [f"t{i}" for i in range(12)]
    msg = str(unknown_task("sim", "t1x", names, lead="Tasks: ", limit=3, more="; see docs",
                           note="(add one)"))
    assert msg == ("unknown sim task 't1x'. Did you mean 't1'? Tasks: t0, t1, t2, ... "
                   "(12 in all; see docs) (add one)")
    assert str(unknown_task("sim", "zzz", ["a", "b"])) == "unknown sim task 'zzz'. Available: a, b"


@pytest.mark.parametrize("member", MEMBERS)
def test_members_share_the_family_config(member: type[RobosuiteFamilySimulator]) -> None:
    assert issubclass(member, RobosuiteFamilySimulator)
    assert issubclass(member.Config, RobosuiteFamilyConfig)
    fields = member.Config.model_fields
    for name in RobosuiteFamilyConfig.model_fields:
        assert fields[name].description, f"{member.name}.{name} has no description"
    c = member.Config()
    assert (c.control_freq, c.horizon, c.max_render_size) == (20, 20000, 1024)


# ------------------------------------------------------------------ real physics


TASKS = {"lift": RobosuiteTask(env_name="Lift", instruction="Lift the red cube off the table.",
                               objects=("cube",), bodies=lambda env: {"cube": [env.cube.root_body]},
                               workspace=((-0.4, -0.4, 0.8), (0.4, 0.4, 1.25)))}


class Minimal(RobosuiteFamilySimulator):
    """The minimal member of docs/plugins/simulator.md."""

    name: ClassVar[str] = "minimal"
    requires: ClassVar[tuple[str, ...]] = ("mujoco", "robosuite")

    class Config(RobosuiteFamilyConfig):
        pass

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        return list(TASKS)

    def build_env(self, task: str) -> Any:
        quiet_robosuite()
        c = self.config
        env = make_env(TASKS[task].env_name, robot="Panda", control_freq=c.control_freq,
                       horizon=c.horizon, hard_reset=False, seed=0)
        self.check_cameras(env, f"minimal task '{task}'")
        return env

    def scene_task(self, env: Any, case: Case) -> RobosuiteTask:
        return TASKS[case.task]


@pytest.fixture(scope="module")
def minimal() -> Iterator[Minimal]:
    pytest.importorskip("robosuite")
    sim = Minimal()
    yield sim
    sim.close()


@pytest.mark.slow
class TestMinimalMember(SimulatorContract):
    """(Cheap registration is checked above, on the family module: this test module is not
    importable from the contract's subprocess.)"""

    @pytest.fixture
    def simulator(self, minimal: Minimal) -> Minimal:
        return minimal


@pytest.mark.slow
def test_a_missing_camera_names_the_ones_there() -> None:
    pytest.importorskip("robosuite")
    sim = Minimal(Minimal.Config(cameras=("agentview", "nope")))
    with pytest.raises(HevoError, match=r"minimal task 'lift' has no camera 'nope'; it has: .*"
                                        r"agentview"):
        sim.open(Case(task="lift", seed=0))
    assert len(sim.envs) == 0
    ok = Minimal()
    try:
        assert isinstance(ok.open(Case(task="lift", seed=0)), RobosuiteScene)
    finally:
        ok.close()
