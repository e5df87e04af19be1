"""The API for executor authors: run a rollout in a worker, and what a lost one becomes.

An executor (``plugins/executors/local.py``, ``ray.py``, a third party's) needs only this module
and :mod:`hevo.core`: :func:`run_rollout` in whatever process it runs rollouts in (that process
becomes the rollout's scene worker and keeps its plugins warm in :func:`world`),
:func:`failed_outcome` for a rollout that produced nothing (a worker that died, a time limit it
killed), and :func:`should_retry`, the one retry rule. Workers write nothing under the results
directory; the executor hands each :class:`~hevo.core.RolloutOutcome` to ``on_done`` with its job.
"""

from __future__ import annotations

from .contracts import RolloutJob, RolloutOutcome
from .models import ExitReason, Rollout
from .plugins import registry
from .rollout import RolloutWorld, run_rollout, world

__all__ = ["RolloutWorld", "failed_outcome", "registry", "run_rollout", "should_retry", "world"]


def failed_outcome(job: RolloutJob, reason: ExitReason, error: str, *, attempts: int = 1,
                   wall_s: float = 0.0) -> RolloutOutcome:
    """The outcome of a job that produced no rollout of its own (``infra_error`` after its
    retries, ``time_limit`` when the executor killed it): a failure, with the reason."""
    return RolloutOutcome(rollout=Rollout(
        case=job.case, harness_commit=job.harness_commit, agent=job.components["agent"]["type"],
        success=False, exit_reason=reason, error=error, attempts=attempts,
        wall_s=round(wall_s, 3), campaign=job.campaign, label=job.label, tree=job.tree))


def should_retry(reason: ExitReason, attempt: int, retries: int) -> bool:
    """Only infrastructure failures are retried, and only ``retries`` times: anything else is
    evidence about the harness and is kept as it is."""
    return reason == ExitReason.infra_error and attempt <= retries
