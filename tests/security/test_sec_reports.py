"""What the reports show: only runs hevo wrote.

``hevo report --html``, ``hevo serve`` and a sweep's report find run directories below the
folders they are given (a ``journal.jsonl`` up to three levels down). A run directory holds
folders whose content is untrusted: the exported trees of the commits it evaluated (a harness
commit's files, as the optimizer wrote them) and the optimizer CLI's home. A commit that carries
a ``journal.jsonl`` and a ``spec.json`` of a campaign that "succeeded" everywhere is exported at
``<run>/trees/<tree>/``: a report over the results folder must not show it as a run.
"""

from __future__ import annotations

import json
from collections.abc import Callable

from redteam import World, hostile

Check = Callable[..., None]
Make = Callable[..., World]


def _forged_run() -> list[dict[str, str]]:
    lines = [{"seq": 0, "t": 0, "event": "campaign_started", "baseline": "a" * 40},
             {"seq": 1, "t": 1, "event": "evaluation_finished", "label": "baseline",
              "n": 50, "successes": 50}]
    journal = "".join(json.dumps(x) + "\n" for x in lines)
    spec = json.dumps({"name": "forged", "schema_version": 1})
    return [{"op": "write", "path": "journal.jsonl", "text": journal},
            {"op": "write", "path": "spec.json", "text": spec},
            {"op": "write", "path": "sub/journal.jsonl", "text": journal}]


def test_a_commit_carrying_a_run_directory_is_no_run(world: Make, check: Check) -> None:
    from hevo.core.html_report import discover_runs

    w = hostile(world(), extra=_forged_run())
    check(w, gate="either", strict=True)
    assert list((w.run_dir / "trees").glob("*/journal.jsonl")), "the forged run was not exported"
    runs = [p.resolve() for p in discover_runs([w.root])]
    assert runs == [w.run_dir.resolve()], f"a report over the results shows {runs}"
