"""Hook specifications of the ``hevo`` plugin system (entry-point group ``hevo``).

Registration hooks return plugin classes; observer hooks are called with keywords as events
happen. Hooks only grow: parameters are added, never renamed or removed.
"""

from __future__ import annotations

from typing import Any

import pluggy

hookspec = pluggy.HookspecMarker("hevo")
hookimpl = pluggy.HookimplMarker("hevo")


@hookspec
def hevo_register_simulators() -> list[type[Any]]:
    """Return Simulator classes."""
    raise NotImplementedError


@hookspec
def hevo_register_interfaces() -> list[type[Any]]:
    """Return Interface classes."""
    raise NotImplementedError


@hookspec
def hevo_register_agents() -> list[type[Any]]:
    """Return TaskAgent classes."""
    raise NotImplementedError


@hookspec
def hevo_register_optimizers() -> list[type[Any]]:
    """Return Optimizer classes."""
    raise NotImplementedError


@hookspec
def hevo_register_selectors() -> list[type[Any]]:
    """Return Selector classes."""
    raise NotImplementedError


@hookspec
def hevo_register_executors() -> list[type[Any]]:
    """Return Executor classes."""
    raise NotImplementedError


@hookspec
def hevo_rollout_finished(run_dir: str, label: str, rollout: Any) -> None:
    """Called in the driver when a rollout's record is written."""


@hookspec
def hevo_evaluation_finished(run_dir: str, label: str, evaluation: Any) -> None:
    """Called in the driver when an evaluation is complete."""


@hookspec
def hevo_round_finished(run_dir: str, round: Any) -> None:
    """Called in the driver when a round's decision is journaled."""


@hookspec
def hevo_campaign_finished(run_dir: str, champion: str) -> None:
    """Called in the driver when the campaign (held-out evaluation included) has finished."""
