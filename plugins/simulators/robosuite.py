"""robosuite 1.5 as a hevo simulator: Lift, Stack, NutAssemblySquare, PickPlaceCan and Door with a
Panda arm under robosuite's default composite controller (OSC_POSE arm + gripper).

Nothing heavy is imported at module level: robosuite, mujoco and numpy's physics-facing work happen
inside :meth:`RobosuiteSimulator.open` and the scene's methods, so registering the plugin stays
cheap and :meth:`RobosuiteSimulator.task_names` works in the driver without robosuite.

The simulator is the plainest member of the robosuite family (:mod:`.robosuite_family`): its scene
is the family's :class:`RobosuiteScene`, its tasks a static table (:data:`TASKS`).

Seeding rule: every environment is built once per simulator instance with a fixed model seed
(:data:`MODEL_SEED`), then each case re-seeds the environment's generator with
``np.random.default_rng(case.seed)`` and resets it. Placement of the task objects and the robot's
initial joint noise come from that generator, so a case gives the same start in any process, and
reusing an environment gives bit-identical starts to a fresh one. Model-level randomisation (Lift's
cube size, drawn when the model is built) is fixed by :data:`MODEL_SEED` for every case.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from hevo.core import Case, PluginConfig
from pydantic import Field, field_validator

from .robosuite_family import (
    DEFAULT_CAMERAS,
    Bounds,
    RobosuiteFamilyConfig,
    RobosuiteFamilySimulator,
    RobosuiteScene,
    RobosuiteTask,
    make_env,
    quiet_robosuite,
)

#: Seed every environment's model is built with; case seeds only drive the per-episode draws.
MODEL_SEED = 0


def _can_bodies(env: Any) -> dict[str, list[str]]:
    i = env.object_id
    return {
        "can": [env.objects[i].root_body],
        "bin": ["bin2"],
        "goal": [env.visual_objects[i].root_body],
    }


TASKS: dict[str, RobosuiteTask] = {
    "lift": RobosuiteTask(
        env_name="Lift",
        instruction="Lift the red cube off the table.",
        objects=("cube",),
        bodies=lambda env: {"cube": [env.cube.root_body]},
        workspace=((-0.4, -0.4, 0.8), (0.4, 0.4, 1.25)),
    ),
    "stack": RobosuiteTask(
        env_name="Stack",
        instruction="Stack the red cube (cubeA) on top of the green cube (cubeB).",
        objects=("cubeA", "cubeB"),
        bodies=lambda env: {"cubeA": [env.cubeA.root_body], "cubeB": [env.cubeB.root_body]},
        workspace=((-0.4, -0.4, 0.8), (0.4, 0.4, 1.25)),
    ),
    "square": RobosuiteTask(
        env_name="NutAssemblySquare",
        instruction=(
            "Pick up the brown square nut by its handle and fit it over the square peg, "
            "so that the peg goes through the nut's hole."
        ),
        objects=("nut", "peg"),
        bodies=lambda env: {"nut": [env.nuts[env.nut_id].root_body], "peg": ["peg1"]},
        workspace=((-0.4, -0.4, 0.82), (0.4, 0.4, 1.27)),
    ),
    "can": RobosuiteTask(
        env_name="PickPlaceCan",
        instruction=(
            "Pick up the red can from the light wooden bin and put it into the dark bin's "
            "compartment that holds the grey can-shaped marker (the goal)."
        ),
        objects=("can", "bin", "goal"),
        bodies=_can_bodies,
        workspace=((-0.1, -0.5, 0.8), (0.3, 0.53, 1.25)),
    ),
    "door": RobosuiteTask(
        env_name="Door",
        instruction="Open the door: turn its handle to release the latch, then swing the door open.",
        objects=("door", "handle"),
        bodies=lambda env: {
            "door": [env.door.root_body],
            "handle": [env.door.latch_body],
        },
        workspace=((-0.45, -0.5, 0.8), (0.25, 0.25, 1.3)),
    ),
}

TaskName = Literal["lift", "stack", "square", "can", "door"]


class RobosuiteSimulator(RobosuiteFamilySimulator):
    """robosuite tasks with a Panda arm, offscreen rendering, one environment per task reused
    across cases."""

    name: ClassVar[str] = "robosuite"
    requires: ClassVar[tuple[str, ...]] = ("mujoco", "robosuite")
    extra: ClassVar[str] = "robosuite"

    class Config(RobosuiteFamilyConfig):
        robot: Literal["Panda"] = Field(
            default="Panda", description="Robot arm (only Panda's gripper is mapped here).")
        tasks: tuple[TaskName, ...] = Field(
            default=("lift", "stack", "square", "can", "door"),
            description="Tasks this simulator offers: lift (Lift), stack (Stack), square "
                        "(NutAssemblySquare), can (PickPlaceCan), door (Door).")
        cameras: tuple[str, ...] = Field(
            default=DEFAULT_CAMERAS, min_length=1,
            description="Cameras the scene renders. The defaults exist in every task; "
                        "'sideview' exists in all but can, 'robot0_robotview' in all.")
        settle_steps: int = Field(
            default=10, ge=0, le=200,
            description="Control steps run at open, arm held still and gripper opening, so "
                        "that objects (placed a little above their supports) come to rest "
                        "before the episode starts; not counted in the episode's steps.")
        init_noise: float = Field(
            default=0.02, ge=0.0, le=0.2,
            description="Gaussian noise (radians) on the robot's initial joints, drawn from the "
                        "case seed; 0 starts every case from the same arm pose.")

        @field_validator("tasks")
        @classmethod
        def _distinct(cls, v: tuple[str, ...]) -> tuple[str, ...]:
            if len(set(v)) != len(v):
                raise ValueError("tasks are listed twice")
            if not v:
                raise ValueError("at least one task is needed")
            return v

    config: Config

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        tasks = getattr(config, "tasks", None)
        return list(tasks) if tasks is not None else list(TASKS)

    def build_env(self, task: str) -> Any:
        quiet_robosuite()
        c = self.config
        env = make_env(
            TASKS[task].env_name,
            robot=c.robot,
            control_freq=c.control_freq,
            horizon=c.horizon,
            reward_shaping=False,
            hard_reset=False,
            initialization_noise={"magnitude": c.init_noise, "type": "gaussian"},
            seed=MODEL_SEED,
        )
        self.check_cameras(env, f"robosuite task '{task}'")
        return env

    def scene_task(self, env: Any, case: Case) -> RobosuiteTask:
        return TASKS[case.task]

    def settle(self, scene: RobosuiteScene) -> None:
        for _ in range(self.config.settle_steps):
            scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
        scene.steps = 0


__all__ = ["MODEL_SEED", "TASKS", "Bounds", "RobosuiteScene", "RobosuiteSimulator", "TaskName",
           "quiet_robosuite"]
