"""Failure signatures on synthetic timelines, and the evidence manifest built from them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from hevo.core import Case, Evaluation, ExitReason, Rollout, TimelineEvent
from hevo.core.evidence import SIGNATURES, build_evidence, signatures


def fb(name: str, **data: Any) -> TimelineEvent:
    return TimelineEvent(t=0.0, kind="feedback", name=name, data=data)


def execute(holding: str | None = None, opening: float = 1.0, reached: bool = True,
            residual: float = 0.0, blocked: bool = False) -> TimelineEvent:
    return fb("execute", holding=holding, gripper_opening=opening, reached=reached,
              residual_m=residual, blocked=blocked)


def grip(close: bool) -> TimelineEvent:
    return fb("gripper", close=close)


def rollout(*events: TimelineEvent, success: bool = False,
            exit_reason: ExitReason = ExitReason.done, seed: int = 0,
            frames: tuple[str, ...] = (), error: str | None = None) -> Rollout:
    return Rollout(case=Case(task="lift", seed=seed), harness_commit="c" * 40, agent="fake",
                   success=success, exit_reason=exit_reason, timeline=events, frames=frames,
                   error=error)


HELD = [grip(True), execute("block", 0.4)]


@pytest.mark.parametrize(("events", "expected"), [
    ([execute()], ["never_grasped", "premature_end"]),
    ([grip(True), execute(None, 0.0)], ["never_grasped", "closed_on_nothing", "premature_end"]),
    ([*HELD, execute(None, 0.0)], ["closed_on_nothing", "dropped_while_holding",
                                   "premature_end"]),
    ([*HELD, grip(False), execute(None, 1.0)], ["released_not_placed", "premature_end"]),
    ([*HELD, fb("target", clipped=True, pose={})], ["target_clipped", "premature_end"]),
    ([*HELD, execute("block", 0.4, reached=False, residual=0.05)],
     ["target_not_reached", "premature_end"]),
    ([*HELD, execute("block", 0.4, reached=False, residual=0.01)], ["premature_end"]),  # < 2 cm
    ([*HELD, execute("block", 0.4, blocked=True)], ["blocked", "premature_end"]),
    ([*HELD, TimelineEvent(t=0, kind="tool_call", name="move", text="too far", is_error=True)],
     ["tool_errors", "premature_end"]),
], ids=["never_grasped", "closed_on_nothing", "dropped", "released", "clipped", "not_reached",
        "small_residual", "blocked", "tool_errors"])
def test_signatures(events: list[TimelineEvent], expected: list[str]) -> None:
    assert signatures(rollout(*events)) == expected


@pytest.mark.parametrize("reason", [r for r in ExitReason if r != ExitReason.done])
def test_exit_reason_is_a_signature(reason: ExitReason) -> None:
    assert signatures(rollout(*HELD, exit_reason=reason)) == [reason.value]
    assert reason.value in SIGNATURES


def test_success_is_only_success() -> None:
    assert signatures(rollout(execute(None, 0.0), success=True)) == ["success"]


def test_signatures_read_the_control_plane_not_the_harness() -> None:
    # the harness may claim it holds the block; only the controller's feedback counts
    claim = TimelineEvent(t=0, kind="tool_call", name="grip", text="holding=block",
                          data={"holding": "block"})
    assert signatures(rollout(claim, execute(None))) == ["never_grasped", "premature_end"]


def test_every_signature_has_a_meaning() -> None:
    assert all(v.strip() for v in SIGNATURES.values())


def test_build_evidence(tmp_path: Path) -> None:
    run = tmp_path / "run"
    frame = run / "rollouts" / "train" / "lift__1" / "frame_000.png"
    frame.parent.mkdir(parents=True)
    frame.write_bytes(b"\x89PNG...")
    rel = "rollouts/train/lift__1/frame_000.png"
    ev = Evaluation(harness_commit="c" * 40, case_set="train", rollouts=(
        rollout(*HELD, success=True, seed=0),
        rollout(execute(), seed=1, frames=(rel,)),
        rollout(execute(), seed=2, exit_reason=ExitReason.turn_limit)))
    out = tmp_path / "evidence"
    (out / "stale").mkdir(parents=True)  # rebuilt from scratch
    m = build_evidence(ev, run, out)
    assert not (out / "stale").exists()
    assert json.loads((out / "manifest.json").read_text()) == m
    assert (m["successes"], m["n"], m["case_set"]) == (1, 3, "train")
    assert m["signature_counts"] == {"never_grasped": 2, "premature_end": 1, "turn_limit": 1}
    assert set(m["signature_meanings"]) == set(m["signature_counts"])
    c1 = m["cases"][1]
    assert c1["case"] == "lift:1" and c1["page"] == "cases/lift__1.md"
    assert c1["timeline"][0]["kind"] == "feedback"  # the complete trajectory, not a summary
    assert c1["frames"] == ["frames/lift__1/frame_000.png"]
    assert (out / c1["frames"][0]).read_bytes() == b"\x89PNG..."
    page = (out / "cases" / "lift__1.md").read_text()
    assert page.startswith("# lift:1: FAILURE") and "never_grasped" in page
    assert "![frame](../frames/lift__1/frame_000.png)" in page
    index = (out / "README.md").read_text()
    assert "1/3 successes" in index and "[lift:2](cases/lift__2.md)" in index


def test_evidence_links_only_frames_inside_the_run_dir(tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "rollouts").mkdir(parents=True)
    outside = tmp_path / "spec.json"
    outside.write_text('{"heldout": "secret cases"}')
    (run / "rollouts" / "link.png").symlink_to(outside)
    r = rollout(execute(), frames=("../spec.json", str(outside), "rollouts/link.png"))
    m = build_evidence(Evaluation(harness_commit="c" * 40, case_set="train", rollouts=(r,)),
                       run, tmp_path / "evidence")
    assert m["cases"][0]["frames"] == []
    assert "secret cases" not in "".join(
        p.read_text() for p in (tmp_path / "evidence").rglob("*") if p.is_file())


def test_evidence_is_redacted_even_from_an_unredacted_record(tmp_path: Path) -> None:
    """Records are redacted when stored, but evidence may be built from an older one; a page
    that keeps only an error's tail must not keep the tail of a secret either."""
    from hevo.core.redact import Redactor

    secret = "Zq8-" + "w7Xy" * 10
    red = Redactor(env={"SERVICE_TOKEN": secret})
    error = "boom: " + secret + "\n" + "x" * 2990  # the page keeps the error's last 3000 chars
    call = TimelineEvent(t=0, kind="tool_call", name="env", arguments={"k": secret},
                         text=f"SERVICE_TOKEN={secret}", data={"v": secret})
    r = rollout(call, execute(), error=error)
    build_evidence(Evaluation(harness_commit="c" * 40, case_set="train", rollouts=(r,)),
                   tmp_path, tmp_path / "evidence", redactor=red)
    text = "".join(p.read_text() for p in (tmp_path / "evidence").rglob("*") if p.is_file())
    assert secret[:12] not in text and secret[-12:] not in text
    assert "[REDACTED:env:SERVICE_TOKEN]" in text
