"""Registers hevo's builtin plugins. Imports stay cheap: each plugin module imports its heavy
dependencies (robosuite, mujoco, cv2, viser, ...) inside the methods that need them."""

from __future__ import annotations

from typing import Any

from hevo.core import hookimpl


@hookimpl
def hevo_register_selectors() -> list[type[Any]]:
    from .selectors import ChampionChallenger, PairedTest, Sequential, Unconditional

    return [Unconditional, ChampionChallenger, PairedTest, Sequential]


@hookimpl
def hevo_register_executors() -> list[type[Any]]:
    from .executors.batched import BatchedExecutor
    from .executors.local import LocalExecutor
    from .executors.ray import RayExecutor

    return [LocalExecutor, RayExecutor, BatchedExecutor]


@hookimpl
def hevo_register_simulators() -> list[type[Any]]:
    from .simulators.libero import LiberoSimulator
    from .simulators.mjwarp import MjwarpSimulator
    from .simulators.pybullet import PybulletSimulator
    from .simulators.robocasa import RobocasaSimulator
    from .simulators.robosuite import RobosuiteSimulator

    return [RobosuiteSimulator, LiberoSimulator, PybulletSimulator, RobocasaSimulator,
            MjwarpSimulator]


@hookimpl
def hevo_register_interfaces() -> list[type[Any]]:
    from .interfaces.camera import CameraInterface
    from .interfaces.viser import ViserInterface

    return [CameraInterface, ViserInterface]


@hookimpl
def hevo_register_agents() -> list[type[Any]]:
    from .agents.claude import ClaudeAgent
    from .agents.codex import CodexAgent
    from .agents.openai import OpenAIAgent
    from .agents.scripted import ScriptedAgent

    return [ScriptedAgent, CodexAgent, ClaudeAgent, OpenAIAgent]


@hookimpl
def hevo_register_optimizers() -> list[type[Any]]:
    from .optimizers.claude import ClaudeOptimizer
    from .optimizers.codex import CodexOptimizer
    from .optimizers.mutate import MutateOptimizer

    return [MutateOptimizer, CodexOptimizer, ClaudeOptimizer]
