"""``hevo try``: one rollout of one case with the live view up, its frames kept.

A use case like the campaign and ``hevo eval``: it builds a job the way they do (the exported
tree, the one seeding rule, the spec's sandbox) and runs it in this process's scene worker.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .live import LiveView, set_context, subscribe
from .models import Case, Rollout


def try_out_dir(results_dir: Path, case: Case) -> Path:
    """Where ``hevo try`` keeps a rollout by default: ``<results_dir>/try/<case>-<time>``."""
    return Path(results_dir) / "try" / f"{case.slug}-{time.strftime('%Y%m%d-%H%M%S')}"


def try_case(spec_path: Path, case: str | Case, harness_ref: str | None = None,
             out_dir: Path | None = None, on_view: Callable[[LiveView], None] | None = None,
             max_frames: int = 1000, hold: Callable[[], None] | None = None) -> Rollout:
    """Run one rollout of a campaign spec's world with the live view on, in this process, and
    keep its record and every frame in ``out_dir``.

    Args:
        spec_path: the campaign spec (its simulator, interface, agent and rollout limits).
        case: ``TASK:SEED`` (need not be one of the spec's cases).
        harness_ref: a ref of the spec's harness repository (default: the spec's base ref), or
            a harness folder. Nothing in the repository is changed.
        out_dir: where the record (``rollout.json``), frames (``rollout/frame_*.png``) and the
            exported harness go; default ``<results_dir>/try/<case>-<time>``.
        on_view: called with the live view when the interface announces it (the CLI prints
            ``view.line()``).
        max_frames: most frames kept.
        hold: called after the rollout, before the live view closes (the CLI's ``--hold``
            waits for Enter there, so a person can look at the final scene).

    Returns:
        The rollout (also written to ``out_dir/rollouts/try/<case>.json``, frames beside it;
        the exported harness under ``out_dir/trees/``).
    """
    from .errors import HevoError, SpecError
    from .harness import init_harness
    from .models import Case as CaseModel
    from .plugins import registry
    from .rollout import RolloutWorld, run_rollout
    from .spec import load_spec

    spec = load_spec(Path(spec_path))
    try:
        c = case if isinstance(case, CaseModel) else CaseModel.parse(case)
    except ValueError as e:
        raise HevoError(f"--case: {e}") from None
    reg = registry()
    simcls: Any = reg.get("simulator", spec.simulator.type)
    sim_sec = spec.section("simulator")
    sim_sec.pop("type")
    tasks = simcls.task_names(simcls.Config(**sim_sec))
    if c.task not in tasks:
        from .errors import unknown_name

        raise SpecError([f"--case: {unknown_name('task', c.task, tasks)}"], str(spec_path))

    out = (Path(out_dir) if out_dir is not None else try_out_dir(spec.results_dir, c)).resolve()
    out.mkdir(parents=True, exist_ok=True)
    from . import records
    from .contracts import RolloutJob
    from .harness import HarnessRepo, export_tree
    from .seeding import rollout_seed

    if harness_ref is not None and Path(harness_ref).is_dir():
        # a plain folder becomes a one-commit repository first, so it is checked and exported
        # exactly as a commit is
        folder = Path(harness_ref).resolve()
        frepo = out / "folder-repo"
        if frepo.exists():
            shutil.rmtree(frepo)
        sha = init_harness(frepo, str(folder))
        exported = export_tree(HarnessRepo(frepo, spec.name), sha, out / "trees", spec.gate)
    else:
        repo = spec.harness.repo
        if not repo.exists():
            if spec.harness.init_from is None:
                raise HevoError(f"harness repository {repo} does not exist; fix: `hevo init "
                                f"{repo}` or set harness.init_from")
            init_harness(repo, spec.harness.init_from)
        hrepo = HarnessRepo(repo, spec.name)
        ref = harness_ref or spec.harness.ref
        found = hrepo.try_resolve(ref)
        if found is None:
            raise HevoError(f"harness ref {ref!r} is not a commit in {repo}; fix: name a branch, "
                            "tag or commit of the harness repository, or a harness folder")
        sha = found
        exported = export_tree(hrepo, sha, out / "trees", spec.gate)
    harness_dir = exported.path

    components = {k: spec.section(k) for k in ("simulator", "interface", "agent")}
    heldout = spec.heldout_set()
    case_set = heldout if heldout is not None and c in heldout.cases else spec.train_set()
    job = RolloutJob(
        case=c, harness_commit=sha, harness_dir=str(harness_dir), run_dir=str(out),
        record_path=str(records.record_path(out, "try", c)), components=components,
        time_limit_s=spec.rollout.time_limit_s, max_turns=spec.rollout.max_turns,
        seed=rollout_seed(spec.seed, case_set.name, exported.tree, c), label="try",
        max_frames=max_frames, retries=0, tree=exported.tree, campaign=spec.name,
        sandbox=spec.sandbox.model_dump(mode="json"),
    )
    from .sandbox import check_available

    check_available(spec.sandbox.mode)
    unsubscribe = subscribe(on_view) if on_view is not None else None
    world = RolloutWorld()
    try:
        set_context(case=c.key, label="try")
        rollout = records.store_outcome(out, job, run_rollout(job, world))
        if hold is not None:
            hold()
        return rollout
    finally:
        world.close()
        set_context()
        if unsubscribe is not None:
            unsubscribe()
