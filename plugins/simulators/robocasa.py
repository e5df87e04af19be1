"""RoboCasa kitchens as a hevo simulator, for users who have RoboCasa and its assets installed.

RoboCasa is not on PyPI as its authors ship it: it needs robosuite's master branch and about 10 GB
of kitchen assets fetched by its own script, so ``hevo`` cannot install it as an extra. Install it
as its README says (robosuite from its master branch, then ``pip install -e robocasa``, then
``python -m robocasa.scripts.setup_macros`` and
``python -m robocasa.scripts.download_kitchen_assets``); this adapter then drives it. Where it is
missing, :meth:`RobocasaSimulator.open` fails with a :class:`HevoError` that says so and how to
install it; :meth:`RobocasaSimulator.task_names` never needs it.

Task names are ``robocasa/<EnvName>`` with RoboCasa's environment class name, e.g.
``robocasa/PickPlaceCounterToCabinet``; the default list is the ten kitchen tasks of the paper's
RoboCasa campaign (drawers, a cabinet, a microwave, pick-and-place between counter, cabinet, sink
and stove, a stove knob and a faucet). Any RoboCasa environment can be added in ``tasks``.

Seeding rule: one environment per task, reused across cases; each case re-seeds the environment's
generator with ``np.random.default_rng(case.seed)`` and resets it. RoboCasa draws the kitchen's
layout and style, the objects and their placement and the robot's spawn from that generator, so a
case fixes its whole scene. The simulator is a member of the robosuite family
(:mod:`.robosuite_family`) and its scene a :class:`RobosuiteScene` (RoboCasa environments are
robosuite environments), so rendering, segmentation, the controller mapping and the grasp sensor
are robosuite's; the verdict is the task's ``_check_success()`` and the instruction its
``get_ep_meta()["lang"]``.

This adapter is written against RoboCasa 1.0's API (``robocasa.environments.kitchen.kitchen``);
hevo's CI cannot run it (see docs/simulators/robocasa.md), so its tests skip there.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

from hevo.core import Case, HevoError, PluginConfig
from hevo.core import unknown_task as _unknown_task
from pydantic import Field, field_validator

from .robosuite_family import (
    RobosuiteFamilyConfig,
    RobosuiteFamilySimulator,
    RobosuiteTask,
    make_env,
)

PREFIX = "robocasa/"
#: The paper's ten RoboCasa kitchen tasks (RoboCasa 1.0 class names).
PAPER_TASKS = (
    "OpenDrawer",
    "CloseDrawer",
    "OpenCabinet",
    "OpenMicrowave",
    "PickPlaceCounterToCabinet",
    "PickPlaceCabinetToCounter",
    "PickPlaceCounterToSink",
    "PickPlaceCounterToStove",
    "TurnOnStove",
    "TurnOnSinkFaucet",
)
INSTALL = (
    "RoboCasa is installed from source, not by hevo: clone robosuite (master branch) and "
    "`pip install -e robosuite`, clone robocasa and `pip install -e robocasa`, then run "
    "`python -m robocasa.scripts.setup_macros` and `python -m "
    "robocasa.scripts.download_kitchen_assets` (about 10 GB). See docs/simulators/robocasa.md")
_DEFAULT_CAMERAS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")


def robocasa_available() -> str | None:
    """None when RoboCasa and its kitchen assets are importable here, else why not."""
    spec = importlib.util.find_spec("robocasa")
    if spec is None or not spec.submodule_search_locations:
        return "RoboCasa is not installed"
    root = Path(next(iter(spec.submodule_search_locations)))
    assets = root / "models" / "assets"
    if not (assets / "objects").is_dir() or not (assets / "textures").is_dir():
        return f"RoboCasa is installed but its kitchen assets are not ({assets}/objects is missing)"
    return None


class RobocasaSimulator(RobosuiteFamilySimulator):
    """RoboCasa kitchen tasks with RoboCasa's mobile Panda, offscreen rendering, one environment
    per task reused across cases."""

    name: ClassVar[str] = "robocasa"
    requires: ClassVar[tuple[str, ...]] = ("mujoco", "robosuite", "robocasa")
    install_hint: ClassVar[str] = INSTALL

    class Config(RobosuiteFamilyConfig):
        tasks: tuple[str, ...] = Field(
            default=PAPER_TASKS, min_length=1,
            description="RoboCasa environment class names offered as robocasa/<EnvName> "
                        "(default: the paper's ten kitchen tasks).")
        robot: str = Field(default="PandaOmron",
                           description="RoboCasa robot (its default mobile Panda).")
        cameras: tuple[str, ...] = Field(
            default=_DEFAULT_CAMERAS, min_length=1,
            description="Cameras the scene renders (RoboCasa's robot-mounted views).")
        layout_ids: list[int] | None = Field(
            default=None, description="Kitchen layouts to draw from (RoboCasa's ids); null: all.")
        style_ids: list[int] | None = Field(
            default=None, description="Kitchen styles to draw from (RoboCasa's ids); null: all.")
        reach_m: float = Field(
            default=1.0, gt=0.1, le=3.0,
            description="Half width of the workspace box around the robot's base, in x and y.")

        @field_validator("tasks")
        @classmethod
        def _names(cls, v: tuple[str, ...]) -> tuple[str, ...]:
            if len(set(v)) != len(v):
                raise ValueError("tasks are listed twice")
            bad = [t for t in v if not t.isidentifier()]
            if bad:
                raise ValueError(f"{bad} are not RoboCasa environment class names")
            return v

    config: Config

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        return [PREFIX + t for t in getattr(config, "tasks", PAPER_TASKS)]

    def unknown_task(self, name: str, available: Sequence[str]) -> HevoError:
        return _unknown_task(self.name, name, available,
                             note="(add any RoboCasa environment to simulator.tasks)")

    def build_env(self, task: str) -> Any:
        env_name = task[len(PREFIX):]
        why = robocasa_available()
        if why is not None:
            raise HevoError(f"the robocasa simulator cannot run here: {why}. {INSTALL}")
        try:
            import robocasa  # noqa: F401  (registers RoboCasa's environments with robosuite)
            import robosuite.controllers  # noqa: F401
        except Exception as e:  # RoboCasa on a released robosuite fails at import
            raise HevoError(f"RoboCasa failed to import ({type(e).__name__}: {e}). {INSTALL}") \
                from e
        c = self.config
        kwargs: dict[str, Any] = {}
        if c.layout_ids is not None:
            kwargs["layout_ids"] = c.layout_ids
        if c.style_ids is not None:
            kwargs["style_ids"] = c.style_ids
        try:
            return make_env(env_name, robot=c.robot, control_freq=c.control_freq,
                            horizon=c.horizon, seed=0, translucent_robot=False, **kwargs)
        except Exception as e:
            raise HevoError(f"RoboCasa could not build {env_name!r}: {type(e).__name__}: {e}") \
                from e

    def reset_env(self, env: Any, case: Case) -> None:
        super().reset_env(env, case)
        # the kitchen (and with it the fixtures' cameras) is drawn at reset: check every case;
        # the environment stays kept
        self.check_cameras(env, f"RoboCasa task '{case.task[len(PREFIX):]}'", close=False)

    def scene_task(self, env: Any, case: Case) -> RobosuiteTask:
        m = env.sim.model
        bodies = _bodies(env)
        base = env.sim.data.body_xpos[m.body_name2id(env.robots[0].robot_model.root_body)]
        r = self.config.reach_m
        bounds = ((float(base[0]) - r, float(base[1]) - r, 0.0),
                  (float(base[0]) + r, float(base[1]) + r, 2.0))

        def bodies_of(_env: Any) -> dict[str, list[str]]:
            return bodies

        return RobosuiteTask(env_name=case.task[len(PREFIX):],
                             instruction=str(env.get_ep_meta().get("lang", "")),
                             objects=tuple(bodies), bodies=bodies_of, workspace=bounds)


def _bodies(env: Any) -> dict[str, list[str]]:
    """Task objects (RoboCasa's object names: obj, container, distr_*) and the fixtures the
    task refers to (cab, counter, sink, ...) -> their root bodies."""
    out: dict[str, list[str]] = {}
    for name, obj in getattr(env, "objects", {}).items():
        out[name] = [obj.root_body]
    for ref, value in getattr(env, "fixture_refs", {}).items():
        fixture = value[0] if isinstance(value, tuple) else value  # 1.0: (fixture, region)
        root = getattr(fixture, "root_body", None)
        if root is not None and ref not in out:
            out[ref] = [root]
    return out


__all__ = ["PAPER_TASKS", "RobocasaSimulator", "robocasa_available"]
