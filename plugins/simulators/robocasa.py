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
case fixes its whole scene. The scene is a :class:`RobosuiteScene` (RoboCasa environments are
robosuite environments), so rendering, segmentation, the controller mapping and the grasp sensor
are robosuite's; the verdict is the task's ``_check_success()`` and the instruction its
``get_ep_meta()["lang"]``.

This adapter is written against RoboCasa 1.0's API (``robocasa.environments.kitchen.kitchen``);
hevo's CI cannot run it (see docs/simulators/robocasa.md), so its tests skip there.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.util
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

from hevo.core import Case, HevoError, PluginConfig, Simulator
from pydantic import Field, field_validator

from .robosuite import RobosuiteScene, _Task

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


def unknown_task(name: str, available: Sequence[str]) -> HevoError:
    close = difflib.get_close_matches(name, list(available), n=1, cutoff=0.6)
    hint = f"Did you mean '{close[0]}'? " if close else ""
    return HevoError(f"unknown robocasa task '{name}'. {hint}Available: {', '.join(available)} "
                     "(add any RoboCasa environment to simulator.tasks)")


class RobocasaSimulator(Simulator):
    """RoboCasa kitchen tasks with RoboCasa's mobile Panda, offscreen rendering, one environment
    per task reused across cases."""

    name: ClassVar[str] = "robocasa"
    requires: ClassVar[tuple[str, ...]] = ("mujoco", "robosuite", "robocasa")
    install_hint: ClassVar[str] = INSTALL

    class Config(PluginConfig):
        tasks: tuple[str, ...] = Field(
            default=PAPER_TASKS, min_length=1,
            description="RoboCasa environment class names offered as robocasa/<EnvName> "
                        "(default: the paper's ten kitchen tasks).")
        robot: str = Field(default="PandaOmron",
                           description="RoboCasa robot (its default mobile Panda).")
        control_freq: int = Field(
            default=20, ge=5, le=100,
            description="Controller steps per simulated second (one Scene.apply is one step).")
        horizon: int = Field(
            default=20000, ge=1, le=1_000_000,
            description="Control steps an episode may take; after that apply() leaves the "
                        "world still.")
        cameras: tuple[str, ...] = Field(
            default=_DEFAULT_CAMERAS, min_length=1,
            description="Cameras the scene renders (RoboCasa's robot-mounted views).")
        max_render_size: int = Field(
            default=1024, ge=64, le=4096, description="Largest width or height render() accepts.")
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

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self._envs: dict[str, Any] = {}
        self._epochs: dict[str, int] = {}

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        return [PREFIX + t for t in getattr(config, "tasks", PAPER_TASKS)]

    def _env(self, env_name: str) -> Any:
        env = self._envs.get(env_name)
        if env is not None:
            return env
        why = robocasa_available()
        if why is not None:
            raise HevoError(f"the robocasa simulator cannot run here: {why}. {INSTALL}")
        try:
            import robocasa  # noqa: F401  (registers RoboCasa's environments with robosuite)
            import robosuite
            from robosuite.controllers import load_composite_controller_config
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
            env = robosuite.make(
                env_name,
                robots=c.robot,
                controller_configs=load_composite_controller_config(controller=None,
                                                                    robot=c.robot),
                has_renderer=False,
                has_offscreen_renderer=True,
                use_camera_obs=False,
                use_object_obs=False,
                ignore_done=True,
                control_freq=c.control_freq,
                horizon=c.horizon + 1,
                seed=0,
                translucent_robot=False,
                **kwargs,
            )
        except Exception as e:
            raise HevoError(f"RoboCasa could not build {env_name!r}: {type(e).__name__}: {e}") \
                from e
        self._envs[env_name] = env
        return env

    def open(self, case: Case) -> RobosuiteScene:
        import numpy as np

        names = self.task_names(self.config)
        if case.task not in names:
            raise unknown_task(case.task, names)
        env_name = case.task[len(PREFIX):]
        env = self._env(env_name)
        self._epochs[case.task] = self._epochs.get(case.task, 0) + 1
        env.rng.bit_generator.state = np.random.default_rng(case.seed).bit_generator.state
        env.reset()
        m = env.sim.model
        available = [m.camera_id2name(i) for i in range(m.ncam)]
        missing = [cam for cam in self.config.cameras if cam not in available]
        if missing:
            raise HevoError(f"RoboCasa task '{env_name}' has no camera "
                            f"{', '.join(map(repr, missing))}; it has: {', '.join(available)}. "
                            "Fix simulator.cameras in the spec.")
        bodies = _bodies(env)
        base = env.sim.data.body_xpos[m.body_name2id(env.robots[0].robot_model.root_body)]
        r = self.config.reach_m
        bounds = ((float(base[0]) - r, float(base[1]) - r, 0.0),
                  (float(base[0]) + r, float(base[1]) + r, 2.0))

        def bodies_of(_env: Any) -> dict[str, list[str]]:
            return bodies

        task = _Task(env_name=env_name, instruction=str(env.get_ep_meta().get("lang", "")),
                     objects=tuple(bodies), bodies=bodies_of, workspace=bounds)
        name = case.task
        scene = RobosuiteScene(env, name, task, tuple(self.config.cameras), self.config.horizon,
                               self.config.max_render_size, lambda: self._epochs.get(name, 0))
        scene.info = dataclasses.replace(scene.info, name=name)
        return scene

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._epochs.clear()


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
