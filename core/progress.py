"""Rich progress for the CLI: a bar per evaluation, a line per round."""

from __future__ import annotations

from types import TracebackType
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from .models import Evaluation, Rollout, Round


class RichReporter:
    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(highlight=False)
        self.progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("[green]{task.fields[ok]} ok"), TimeElapsedColumn(),
            TimeRemainingColumn(), console=self.console, transient=False,
        )
        self._tasks: dict[str, Any] = {}
        self._ok: dict[str, int] = {}

    def __enter__(self) -> RichReporter:
        self.progress.start()
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.progress.stop()

    def evaluation_started(self, label: str, total: int, done: int) -> None:
        if label in self._tasks:
            return
        self._ok[label] = 0
        self._tasks[label] = self.progress.add_task(f"eval {label}", total=total,
                                                    completed=done, ok="?" if done else 0)

    def rollout_finished(self, label: str, rollout: Rollout) -> None:
        task = self._tasks.get(label)
        if task is None:
            return
        self._ok[label] += rollout.success
        self.progress.update(task, advance=1, ok=self._ok[label])

    def evaluation_finished(self, label: str, evaluation: Evaluation) -> None:
        task = self._tasks.get(label)
        if task is not None:
            self.progress.update(task, completed=evaluation.n, ok=evaluation.successes)

    def round_finished(self, rnd: Round) -> None:
        d = rnd.decision
        if rnd.challenger is None:
            verdict = "[red]no challenger[/]"
            score = ""
        else:
            verdict = "[bold green]promoted[/]" if d and d.promote else "[yellow]rejected[/]"
            score = f" {rnd.challenger_successes} vs champion {rnd.champion_successes}"
        self.progress.console.print(
            f"round {rnd.index}: challenger {(rnd.challenger or '-')[:10]}{score} -> {verdict}"
            f" ({d.reason if d else ''}) [dim]{rnd.summary[:70]}[/]")

    def message(self, text: str) -> None:
        self.progress.console.print(f"[dim]{text}[/]")
