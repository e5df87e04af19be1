"""Registers the fakes. Load with ``HEVO_PLUGINS=hevo.testing.plugin`` (worker processes
inherit it)."""

from __future__ import annotations

from typing import Any

from hevo.core import hookimpl


@hookimpl
def hevo_register_simulators() -> list[type[Any]]:
    from .fakes import FakeSimulator

    return [FakeSimulator]


@hookimpl
def hevo_register_interfaces() -> list[type[Any]]:
    from .fakes import FakeInterface

    return [FakeInterface]


@hookimpl
def hevo_register_agents() -> list[type[Any]]:
    from .fakes import FakeAgent

    return [FakeAgent]


@hookimpl
def hevo_register_optimizers() -> list[type[Any]]:
    from .fakes import FakeOptimizer

    return [FakeOptimizer]
