"""Cost and budget: token usage per rollout, evaluation and round, priced by the spec's table;
a budget stops the campaign cleanly between rollouts, and a larger budget resumes it.

The task agent is the real ``openai`` agent (in the executor's worker processes) against a
scripted chat-completions server that reports fixed token counts, so every cost is known.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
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

#: every model response: 10k input tokens (4k of them cached), 1k output
TOKENS = Tokens(input=10_000, cached=4_000, output=1_000)
PRICE = {"input_per_mtok": 2.0, "cached_input_per_mtok": 0.5, "output_per_mtok": 8.0}
#: per response: 6k x $2 + 4k x $0.5 + 1k x $8 per million = $0.022; two responses a rollout
PER_ROLLOUT = 2 * (6_000 * 2.0 + 4_000 * 0.5 + 1_000 * 8.0) / 1e6


def policy(ex: Exchange) -> Turn:
    """Stateless, so parallel workers can share it: locate, then end."""
    if not ex.outputs:
        return Turn(text="locating", calls=[Call("locate", {"name": "block"})], tokens=TOKENS)
    return Turn(text="ending", calls=[Call("end")], tokens=TOKENS)


@pytest.fixture
def llm_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for k, v in llm_plugin_env(tmp_path / "plugins").items():
        monkeypatch.setenv(k, v)
    monkeypatch.syspath_prepend(str(tmp_path / "plugins"))
    monkeypatch.setenv("HEVO_TEST_KEY", "sk-local")
    reset_registry()


def spec_for(srv: ChatServer, budget: float | None) -> dict[str, Any]:
    return {
        "agent": {"type": "openai", "model": "local-vlm", "base_url": srv.base_url,
                  "api_key_env": "HEVO_TEST_KEY"},
        "executor": {"type": "local", "workers": 1},
        "rounds": 1, "heldout": None, "budget_usd": budget,
        "prices": {"local-vlm": PRICE},
    }


def test_budget_stops_between_rollouts_and_resumes(fake_campaign: Any, llm_env: None) -> None:
    with loopback_only(), ChatServer(policy) as srv:
        camp = fake_campaign(**spec_for(srv, budget=2.5 * PER_ROLLOUT))
        first = camp.run()
        assert first.stopped and "budget" in first.stopped
        done = camp.events("rollout")
        # two rollouts fit; a third (about the mean cost) would pass the budget
        assert len(done) == 2 and len(srv.requests) == 4
        assert all(r["cost_usd"] == pytest.approx(PER_ROLLOUT) for r in done)
        assert all(r["tokens"] == 2 * (10_000 + 1_000) for r in done)
        assert camp.events("stopped")
        assert sum(r["cost_usd"] for r in done) <= 2.5 * PER_ROLLOUT

        camp.rewrite(budget_usd=100.0)
        second = camp.run()
    assert second.stopped is None and len(second.rounds) == 1
    rollouts = camp.events("rollout")
    assert len(rollouts) == 8, "B=4 for the champion and 4 for the challenger"
    assert len({(r["label"], r["case"]) for r in rollouts}) == 8, "a rollout ran twice"
    assert len(srv.requests) == 16

    # per evaluation: the task agent's usage; per round: the optimizer's (the fake has none)
    evals = camp.events("evaluation_finished")
    assert [e["usage"]["input_tokens"] for e in evals] == [4 * 20_000, 4 * 20_000]
    assert [e["usage"]["cached_input_tokens"] for e in evals] == [4 * 8_000, 4 * 8_000]
    rnd = camp.events("round")[0]["round"]
    assert rnd["usage"]["input_tokens"] == 0
    from hevo.core.campaign import Campaign

    c = Campaign(camp.load())
    c._prepare()
    assert c.spent_usd() == pytest.approx(8 * PER_ROLLOUT)


def test_unpriced_models_cost_nothing_and_never_stop(fake_campaign: Any,
                                                     llm_env: None) -> None:
    with loopback_only(), ChatServer(policy) as srv:
        raw = spec_for(srv, budget=0.0001)
        raw["prices"] = {"another-model": PRICE}
        camp = fake_campaign(**raw)
        result = camp.run()
    assert result.stopped is None
    assert all(r["cost_usd"] == 0 for r in camp.events("rollout"))
