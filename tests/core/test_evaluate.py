"""``hevo eval``: harness commits x task agents on a case set, as one grid, resumable.

On the fakes: the baseline fake harness grasps 2 cm above the block (the fake agent then never
lifts it) and a variant grasps at the block's centre, so the grid's rows differ for a known
reason; one column is the real ``openai`` agent against a scripted local server.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from hevo.core import HarnessError, HevoError, SpecError
from hevo.core.evaluate import AgentChoice, evaluate_grid, parse_agent_option
from hevo.core.plugins import reset_registry
from hevo.testing.model_servers import (
    Call,
    ChatServer,
    Exchange,
    Tokens,
    Turn,
    llm_plugin_env,
    loopback_only,
)


def variant(camp: Any, offset: float) -> str:
    """A commit on branch ``better`` with guide.grasp_offset set to ``offset``."""
    camp.git("checkout", "-q", "-b", "better")
    path = camp.harness / "harness.yaml"
    m = yaml.safe_load(path.read_text())
    m["guide"]["grasp_offset"] = offset
    path.write_text(yaml.safe_dump(m, sort_keys=False))
    camp.git("commit", "-qam", "grasp at the centre")
    sha = camp.git("rev-parse", "HEAD")
    camp.git("checkout", "-q", "main")
    return str(sha)


def test_parse_agent_option() -> None:
    base = {"type": "codex", "model": "gpt-5.6-sol", "reasoning_effort": "max"}
    a = parse_agent_option("astra={model: gpt-6-astra}", base)
    assert a == AgentChoice("astra", {"type": "codex", "model": "gpt-6-astra",
                                      "reasoning_effort": "max"})
    b = parse_agent_option("local={type: openai, model: qwen}", base)
    assert b.section == {"type": "openai", "model": "qwen"}
    assert parse_agent_option("sol", base).section == base
    with pytest.raises(HevoError, match="mapping"):
        parse_agent_option("x=[1, 2]", base)


def test_grid_of_harnesses_and_agents_resumes(fake_campaign: Any, tmp_path: Path) -> None:
    camp = fake_campaign()
    better = variant(camp, 0.0)
    out = tmp_path / "eval"
    grid = evaluate_grid(camp.spec_path, ["main", "better"],
                         ["steady={noise: 0.0}", "shaky={type: fake_agent, noise: 0.02}"],
                         cases="heldout", out_dir=out, labels=["baseline", "evolved"])
    assert grid.agents == ["steady", "shaky"] and grid.n_cases == 2
    assert [h for h, _ in grid.harnesses] == ["baseline", "evolved"]
    assert grid.harnesses[1][1] == better
    base, evolved = grid.cell("baseline", "steady"), grid.cell("evolved", "steady")
    assert base is not None and evolved is not None
    assert (base.successes, base.n) == (0, 2) and (evolved.successes, evolved.n) == (2, 2)
    assert all(c.exits for c in grid.cells) and grid.stopped is None
    md = (out / "grid.md").read_text()
    assert "| baseline `" in md and "| 0/2 (0%) |" in md and "| 2/2 (100%) |" in md
    saved = json.loads((out / "grid.json").read_text())
    assert len(saved["cells"]) == 4 and saved["harnesses"][1]["commit"] == better
    assert not (out / "worktrees").exists() or not any((out / "worktrees").iterdir())

    # the same command again runs nothing: every rollout is reused
    msgs: list[str] = []

    class Rep:
        def message(self, text: str) -> None:
            msgs.append(text)

    again = evaluate_grid(camp.spec_path, ["main", "better"],
                          ["steady={noise: 0.0}", "shaky={type: fake_agent, noise: 0.02}"],
                          cases="heldout", out_dir=out, labels=["baseline", "evolved"],
                          reporter=Rep())
    assert "0 rollouts to run, 8 reused" in msgs[0]
    assert [c.successes for c in again.cells] == [c.successes for c in grid.cells]


def test_errors_say_what_to_fix(fake_campaign: Any, tmp_path: Path) -> None:
    camp = fake_campaign()
    with pytest.raises(SpecError, match=r"unknown task agent 'fake_agnet'\. Did you mean"):
        evaluate_grid(camp.spec_path, ["main"], ["x={type: fake_agnet}"], out_dir=tmp_path / "e")
    with pytest.raises(SpecError, match="nosie"):
        evaluate_grid(camp.spec_path, ["main"], ["x={nosie: 1}"], out_dir=tmp_path / "e")
    with pytest.raises(HarnessError, match="no commit 'nope'"):
        evaluate_grid(camp.spec_path, ["nope"], out_dir=tmp_path / "e")
    with pytest.raises(HevoError, match="TASK:SEED"):
        evaluate_grid(camp.spec_path, ["main"], cases="lift-3", out_dir=tmp_path / "e")


def test_a_model_column_with_tokens_and_cost(fake_campaign: Any, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    for k, v in llm_plugin_env(tmp_path / "plugins").items():
        monkeypatch.setenv(k, v)
    monkeypatch.syspath_prepend(str(tmp_path / "plugins"))
    monkeypatch.setenv("HEVO_TEST_KEY", "sk-local")
    reset_registry()

    def policy(ex: Exchange) -> Turn:
        t = Tokens(input=1_000_000, cached=0, output=100_000)
        if not ex.outputs:
            return Turn(calls=[Call("locate", {"name": "block"})], tokens=t)
        return Turn(calls=[Call("end")], tokens=t)

    with loopback_only(), ChatServer(policy) as srv:
        camp = fake_campaign(prices={"local-vlm": {"input_per_mtok": 1.0,
                                                   "output_per_mtok": 10.0}})
        grid = evaluate_grid(
            camp.spec_path, ["main"],
            ["fake", f"vlm={{type: openai, model: local-vlm, base_url: '{srv.base_url}', "
                     "api_key_env: HEVO_TEST_KEY}"],
            cases="lift:0,lift:1,lift:2", out_dir=tmp_path / "eval")
    vlm = grid.cell("main", "vlm")
    assert vlm is not None and vlm.n == 3 and vlm.model == "local-vlm"
    assert vlm.tokens == 3 * 2 * 1_100_000
    assert vlm.cost_usd == pytest.approx(3 * 2 * (1.0 + 1.0))
    assert len(srv.requests) == 6
    assert grid.cell("main", "fake") is not None
