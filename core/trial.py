"""``hevo try``: one rollout of one case with the live view up, its frames kept.

A use case like the campaign and ``hevo eval``: it builds a job the way they do (the exported
tree, the one seeding rule, the spec's sandbox) and runs it in this process's scene worker.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path

from .contracts import Simulator
from .errors import HevoError, SpecError, unknown_name
from .evaluation import Evaluator, InProcess, PluginChoice, Request, RolloutSettings
from .harness import HarnessRepo, init_harness
from .live import LiveView, subscribe
from .models import Case, Rollout
from .plugins import registry
from .rollout import RolloutWorld
from .sandbox import check_available
from .spec import load_spec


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
    spec = load_spec(Path(spec_path))
    try:
        c = case if isinstance(case, Case) else Case.parse(case)
    except ValueError as e:
        raise HevoError(f"--case: {e}") from None
    sim: PluginChoice[Simulator] = PluginChoice.of(registry(), "simulator",
                                                   spec.section("simulator"))
    tasks = sim.plugin.task_names(sim.config)
    if c.task not in tasks:
        raise SpecError([f"--case: {unknown_name('task', c.task, tasks)}"], str(spec_path))

    out = (Path(out_dir) if out_dir is not None else try_out_dir(spec.results_dir, c)).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if harness_ref is not None and Path(harness_ref).is_dir():
        # a plain folder becomes a one-commit repository first, so it is checked and exported
        # exactly as a commit is
        folder = Path(harness_ref).resolve()
        frepo = out / "folder-repo"
        if frepo.exists():
            shutil.rmtree(frepo)
        sha = init_harness(frepo, str(folder))
        hrepo = HarnessRepo(frepo, spec.name)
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

    heldout = spec.heldout_set()
    case_set = heldout if heldout is not None and c in heldout.cases else spec.train_set()
    check_available(spec.sandbox.mode)
    unsubscribe = subscribe(on_view) if on_view is not None else None
    world = RolloutWorld()
    # the engine's job (the exported tree, the one seeding rule, the spec's sandbox), run in
    # this process's scene worker; a try never reuses an earlier record
    engine = Evaluator(repo=hrepo, settings=RolloutSettings.of(spec).replace(
        max_frames=max_frames, retries=0), run_dir=out, runner=InProcess(world),
        trees_root=out / "trees", gate=spec.gate, resume=False)
    try:
        got, _ = engine.run([Request(commit=sha, label="try", cases=(c,),
                                     case_set=case_set.name)])
        rollout = got["try"][c.key]
        if hold is not None:
            hold()
        return rollout
    finally:
        world.close()
        if unsubscribe is not None:
            unsubscribe()
