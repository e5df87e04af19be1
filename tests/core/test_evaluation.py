"""The evaluation engine (``core/evaluation.py``) on the fakes, run in this process: the one
place jobs are made (seeded by the one rule), records reused on resume, one submission for many
requests with each finished job back to its request, the rollout cache, the budgets, and the
journal lines a campaign keeps."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from conftest import FakeCampaign
from hevo.core import RolloutJob, RolloutOutcome
from hevo.core.evaluation import (
    Evaluator,
    InProcess,
    JournalBudget,
    PluginChoice,
    Request,
    RolloutCache,
    RolloutSettings,
    SpecPlugins,
    SpendBudget,
)
from hevo.core.harness import HarnessRepo
from hevo.core.journal import Journal
from hevo.core.models import Case
from hevo.core.plugins import registry
from hevo.core.rollout import RolloutWorld
from hevo.core.seeding import rollout_seed

LIFT = (Case(task="lift", seed=0), Case(task="lift", seed=1))


@pytest.fixture(scope="module")
def world() -> Iterator[RolloutWorld]:
    """One scene worker (this process) for the module: its zygotes start once."""
    w = RolloutWorld()
    yield w
    w.close()


class Counting(InProcess):
    """A real in-process runner that also keeps what it was given."""

    def __init__(self, world: RolloutWorld) -> None:
        super().__init__(world)
        self.submissions: list[list[RolloutJob]] = []

    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]:
        self.submissions.append(list(jobs))
        return super().run(jobs, on_done, should_stop, should_drain)


def _setup(fake_campaign: Callable[..., FakeCampaign], root: Path, **over: Any
           ) -> tuple[Any, HarnessRepo, str]:
    camp = fake_campaign(root=root, **over)
    spec = camp.load()
    repo = HarnessRepo(spec.harness.repo, spec.name)
    return spec, repo, str(repo.resolve("main"))


def test_jobs_records_journal_and_resume(fake_campaign: Callable[..., FakeCampaign],
                                         tmp_path: Path, world: RolloutWorld) -> None:
    spec, repo, base = _setup(fake_campaign, tmp_path / "a", agent={"type": "fake_agent",
                                                                    "noise": 0.01})
    run_dir = tmp_path / "a" / "run"
    journal = Journal(run_dir / "journal.jsonl")
    runner = Counting(world)
    settings = RolloutSettings.of(spec)
    engine = Evaluator(repo=repo, settings=settings, run_dir=run_dir, runner=runner,
                       journal=journal, cost=lambda _q, _r: 0.5)
    req = Request(commit=base, label="train-x", cases=LIFT, case_set="train")
    plans: list[tuple[int, int]] = []
    got, stop = engine.run([req], on_plan=lambda n, reused: plans.append((n, reused)))
    assert stop is None and plans == [(2, 0)] and set(got["train-x"]) == {"lift:0", "lift:1"}
    tree = repo.tree(base)
    (jobs,) = runner.submissions
    for job in jobs:  # the one seeding rule, the exported tree, the settings
        assert job.seed == rollout_seed(spec.seed, "train", tree, job.case)
        assert job.tree == tree and Path(job.harness_dir) == run_dir / "trees" / tree
        assert job.components == dict(settings.components) and job.label == "train-x"
        assert Path(job.record_path) == run_dir / "rollouts" / "train-x" / f"{job.case.slug}.json"
        assert json.loads(Path(job.record_path).read_text())["label"] == "train-x"
    lines = journal.events("rollout")
    assert sorted(e["case"] for e in lines) == ["lift:0", "lift:1"]
    assert all(e["cost_usd"] == 0.5 and e["label"] == "train-x" for e in lines)

    # run again: both records are reused, nothing is submitted or journaled twice
    again, _ = Evaluator(repo=repo, settings=settings, run_dir=run_dir, runner=runner,
                         journal=journal).run([req], on_plan=lambda n, r: plans.append((n, r)))
    assert plans[-1] == (0, 2) and len(runner.submissions) == 1
    assert again["train-x"] == got["train-x"] and len(journal.events("rollout")) == 2
    # without resume (hevo try) every case runs again
    Evaluator(repo=repo, settings=settings, run_dir=run_dir, runner=runner,
              resume=False).run([req])
    assert len(runner.submissions) == 2
    journal.close()


def test_one_submission_many_requests(fake_campaign: Callable[..., FakeCampaign],
                                      tmp_path: Path, world: RolloutWorld) -> None:
    spec, repo, base = _setup(fake_campaign, tmp_path / "b")
    out = tmp_path / "b" / "eval"
    runner = Counting(world)
    seen: list[str] = []

    class Rep:
        def evaluation_started(self, label: str, total: int, done: int) -> None: ...
        def evaluation_finished(self, label: str, evaluation: Any) -> None: ...
        def rollout_finished(self, label: str, rollout: Any) -> None:
            seen.append(f"{label} {rollout.case.key}")

    engine = Evaluator(repo=repo, settings=RolloutSettings.of(spec), run_dir=out,
                       runner=runner, reporter=Rep())
    steady = {"type": "fake_agent", "noise": 0.0}
    shaky = {"type": "fake_agent", "noise": 0.05}
    reqs = [Request(commit=base, label=f"main/{name}", cases=LIFT, case_set="cases",
                    agent=agent, record_dir=out / name)
            for name, agent in (("steady", steady), ("shaky", shaky))]
    got, _ = engine.run(reqs)
    (jobs,) = runner.submissions
    assert [j.components["agent"] for j in jobs] == [steady, steady, shaky, shaky]
    assert sorted(seen) == sorted(f"main/{n} lift:{s}" for n in ("steady", "shaky")
                                  for s in (0, 1))
    for name in ("steady", "shaky"):
        assert {r.label for r in got[f"main/{name}"].values()} == {f"main/{name}"}
        assert sorted(p.name for p in (out / name).glob("*.json")) == ["lift__0.json",
                                                                       "lift__1.json"]


def test_the_rollout_cache_and_budgets(fake_campaign: Callable[..., FakeCampaign],
                                       tmp_path: Path, world: RolloutWorld) -> None:
    spec, repo, base = _setup(fake_campaign, tmp_path / "c")
    settings = RolloutSettings.of(spec)
    cache = RolloutCache(tmp_path / "cache", settings)
    req = Request(commit=base, label="train-x", cases=LIFT, case_set="train")
    runner = Counting(world)
    first = tmp_path / "c" / "one"
    Evaluator(repo=repo, settings=settings, run_dir=first, runner=runner, cache=cache,
              journal=Journal(first / "journal.jsonl")).run([req])
    second = tmp_path / "c" / "two"
    journal = Journal(second / "journal.jsonl")
    heard: list[tuple[str, str, bool]] = []

    class Hooks:  # the registry's notify, as the campaign passes it
        def notify(self, name: str, **kw: Any) -> None:
            heard.append((name, kw["rollout"].case.key, kw["rollout"].cached))

    got, _ = Evaluator(repo=repo, settings=settings, run_dir=second, runner=runner,
                       cache=cache, journal=journal, hooks=Hooks()).run([req])
    assert len(runner.submissions) == 1, "the second run took both from the cache"
    assert all(r.cached and r.cache_key for r in got["train-x"].values())
    assert all(e["cached"] for e in journal.events("rollout"))
    # observers hear of a rollout taken from the cache as of one that ran
    assert sorted(heard) == [("hevo_rollout_finished", "lift:0", True),
                             ("hevo_rollout_finished", "lift:1", True)]

    # budgets: nothing starts once spent; the campaign's counts its journal
    spent = SpendBudget(0.0)
    _, stop = Evaluator(repo=repo, settings=settings, run_dir=tmp_path / "c" / "three",
                        runner=runner, budget=spent).run([req])
    assert stop == "budget" and spent.reason and "budget of $0.00" in spent.reason
    assert len(runner.submissions) == 1
    # hevo eval's budget counts what an earlier run of the same eval spent on the records it
    # reuses: running again with the same budget runs nothing it has no money for
    paid = tmp_path / "c" / "paid"
    runs_before = len(runner.submissions)
    first_b = SpendBudget(1.5)
    Evaluator(repo=repo, settings=settings, run_dir=paid, runner=runner, budget=first_b,
              cost=lambda _q, _r: 1.0).run([req])
    # one rollout ($1), then the next ($1 more, at the mean) would pass $1.50: it drains
    assert first_b.reason and first_b.spent == 1.0
    assert len(list(paid.rglob("lift__*.json"))) == 1
    again = SpendBudget(1.5)
    _, stop = Evaluator(repo=repo, settings=settings, run_dir=paid, runner=runner, budget=again,
                        cost=lambda _q, _r: 1.0).run([req])
    assert stop == "budget" and again.spent == 1.0 and "would be exceeded" in (again.reason or "")
    assert len(runner.submissions) == runs_before + 1, "the second run started nothing"
    assert len(list(paid.rglob("lift__*.json"))) == 1
    jb = JournalBudget(journal, 0.0)
    assert jb.spent() == 0.0 and not jb.over(), "cached rollouts cost nothing"
    journal.append("proposal", round=1, attempt=1, commit=None, message="", usage={},
                   error=None, cost_usd=0.25)
    assert jb.spent() == 0.25 and jb.over() and jb.reason and "would be exceeded" in jb.reason
    journal.close()


def test_plugin_sections_are_validated_once_into_typed_choices(
        fake_campaign: Callable[..., FakeCampaign], tmp_path: Path) -> None:
    from hevo.core import PluginError, Selector
    from pydantic import ValidationError

    spec = fake_campaign(root=tmp_path, executor={"type": "local", "workers": 3}).load()
    plugins = SpecPlugins.of(spec, registry())
    assert plugins.executor.config.workers == 3  # type: ignore[attr-defined]
    assert plugins.agent.section == spec.section("agent")  # what jobs carry, as written
    sel = plugins.selector.build()
    assert isinstance(sel, Selector) and sel.config is plugins.selector.config
    with pytest.raises(ValidationError):
        PluginChoice.of(registry(), "agent", {"type": "fake_agent", "noise": "0.1"})
    with pytest.raises(PluginError, match="fake_agnet"):
        PluginChoice.of(registry(), "agent", {"type": "fake_agnet"})
    # the configs are load_spec's own objects (validated once), also through a copy of the spec
    for k in ("simulator", "interface", "agent", "optimizer", "selector", "executor"):
        assert getattr(plugins, k).config is spec.plugin_config(k) is not None
    assert SpecPlugins.of(spec.model_copy(), registry()).executor.config is \
        plugins.executor.config
    # a section changed after loading is validated again, not taken from load_spec
    other = spec.model_copy(update={"executor": spec.executor.model_copy(
        update={"workers": 1})})
    assert other.plugin_config("executor") is None
    assert SpecPlugins.of(other, registry()).executor.config.workers == 1  # type: ignore[attr-defined]
