"""Errors that reach the user. The CLI prints a :class:`HevoError` without a traceback and exits 2."""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence


class HevoError(Exception):
    """Base of every error hevo raises on purpose: the message says what, where and how to fix."""

    exit_code = 2


class SpecError(HevoError):
    """The campaign spec is invalid. Carries one line per problem: ``field.path: what; fix``."""

    def __init__(self, problems: list[str], source: str | None = None) -> None:
        self.problems = problems
        self.source = source
        head = f"invalid campaign spec {source}" if source else "invalid campaign spec"
        super().__init__(head + ":\n" + "\n".join(f"  - {p}" for p in problems))


class PluginError(HevoError):
    """A plugin could not be found, loaded or registered."""


class HarnessError(HevoError):
    """The harness repository or its manifest is unusable."""


class GateError(HevoError):
    """Raised by an optimizer that cannot produce a challenger at all (not a failed gate check)."""


class ResumeError(HevoError):
    """An existing run directory cannot be resumed with this spec."""


class SandboxError(HevoError):
    """Untrusted code cannot be run as the spec asks: no working sandbox here, or one that could
    not start. The message names the fix (install bubblewrap, or ``sandbox: {mode: off}``)."""


class BudgetExceeded(HevoError):
    """The campaign stopped cleanly because its budget would be exceeded."""


def suggest(name: str, available: Iterable[str]) -> str:
    """Return ``"Did you mean 'x'? "`` for the closest available name, or an empty string."""
    names = list(available)
    close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    if not close:
        # separators are the most common slip: champion-challenger vs champion_challenger
        norm = {n.replace("-", "_").lower(): n for n in names}
        hit = norm.get(name.replace("-", "_").lower())
        close = [hit] if hit else []
    return f"Did you mean '{close[0]}'? " if close else ""


def unknown_name(kind: str, name: str, available: Iterable[str]) -> str:
    names = sorted(available)
    return (
        f"unknown {kind} '{name}'. {suggest(name, names)}"
        f"Available: {', '.join(names) if names else '(none installed)'}"
    )


def unknown_task(simulator: str, name: str, available: Sequence[str], *,
                 lead: str = "Available: ", limit: int | None = None, more: str = "",
                 note: str = "") -> HevoError:
    """The error a simulator raises for a task it does not offer, in every simulator's words:
    ``unknown <simulator> task 'x'. Did you mean 'y'? Available: a, b``.

    Called by a :class:`~hevo.core.Simulator`'s ``open`` (and its task-name parsers); the caller
    raises what it returns.

    Args:
        simulator: the simulator's name (its spec ``type``).
        name: the task that was asked for.
        available: the tasks offered, in the simulator's own order (``task_names(config)``).
        lead: what introduces the list.
        limit: list only the first ``limit`` tasks, then ``, ... (N in all<more>)``.
        more: said after the count when the list is cut (``"; see docs/..."``).
        note: a last sentence, after a space (how to offer another task).

    Returns:
        The :class:`HevoError` to raise.
    """
    names = list(available)
    shown = names if limit is None else names[:limit]
    cut = f", ... ({len(names)} in all{more})" if len(shown) < len(names) else ""
    tail = f" {note}" if note else ""
    return HevoError(f"unknown {simulator} task '{name}'. {suggest(name, names)}{lead}"
                     f"{', '.join(shown)}{cut}{tail}")
