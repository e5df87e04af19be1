"""The evidence manifest: every case's full trajectory, its verdict, and failure signatures
derived from the trajectory. JSON for programs (``manifest.json``), one Markdown page per case
for agents to read (``cases/<task>__<seed>.md``), and an index (``README.md``).

Signatures are derived from the control plane's own feedback events (``kind == "feedback"``),
so they do not depend on what the harness chose to show the agent.

Everything written here passes through :mod:`hevo.core.redact` (records are redacted when they
are stored, but evidence may be built from older records, and the optimizer reads it), and only
frames inside the run directory are linked.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from pathlib import Path
from typing import Any

from .models import Evaluation, ExitReason, Rollout
from .redact import Redactor, default

#: signature -> what it means (shown in the index and used by optimizers)
SIGNATURES: dict[str, str] = {
    "success": "the detector reported success",
    "never_grasped": "the gripper never held a task object",
    "closed_on_nothing": "the gripper closed fully with nothing between the fingers",
    "dropped_while_holding": "an object was held and then lost while the gripper stayed closed",
    "target_clipped": "a target pose was outside the workspace and was clipped",
    "target_not_reached": "an execution ended short of its target (residual > 2 cm)",
    "blocked": "an execution stopped because the arm made no progress (collision or limit)",
    "premature_end": "the agent ended the episode but the detector says failure",
    "released_not_placed": "the agent opened the gripper on a held object and did not succeed",
    "tool_errors": "at least one tool call returned an error",
    "turn_limit": "the episode hit the turn limit",
    "time_limit": "the episode hit the time limit",
    "agent_crash": "the task agent crashed",
    "infra_error": "the rollout failed for an infrastructure reason",
    "harness_error": "the harness's process crashed, broke the protocol or ran past its limits",
    "agent_stopped": "the agent stopped without ending the episode",
}


def signatures(r: Rollout) -> list[str]:
    """Failure signatures of one rollout, in a stable order."""
    if r.success:
        return ["success"]
    out: list[str] = []
    fb = [e for e in r.timeline if e.kind == "feedback" and e.data is not None]
    ex = [e.data for e in fb if e.name == "execute" and e.data]
    held = [d.get("holding") for d in ex]
    if not any(held):
        out.append("never_grasped")
    if any(d.get("holding") is None and d.get("gripper_opening", 1.0) < 0.05 for d in ex):
        out.append("closed_on_nothing")
    closed = False
    prev_held: Any = None
    dropped = released = False
    for e in fb:
        d = e.data or {}
        if e.name == "gripper":
            if not d.get("close") and prev_held:
                released = True
            closed = bool(d.get("close"))
        elif e.name == "execute":
            h = d.get("holding")
            if prev_held and h is None and closed:
                dropped = True
            prev_held = h
    if dropped:
        out.append("dropped_while_holding")
    if released:
        out.append("released_not_placed")
    if any((e.data or {}).get("clipped") for e in fb if e.name == "target"):
        out.append("target_clipped")
    if any(not d.get("reached", True) and d.get("residual_m", 0) > 0.02 for d in ex):
        out.append("target_not_reached")
    if any(d.get("blocked") for d in ex):
        out.append("blocked")
    if any(e.kind == "tool_call" and e.is_error for e in r.timeline):
        out.append("tool_errors")
    if r.exit_reason == ExitReason.done:
        out.append("premature_end")
    else:
        out.append(r.exit_reason.value)
    return out


def _fmt_event(e: Any) -> str:
    if e.kind == "tool_call":
        args = json.dumps(e.arguments or {}, separators=(",", ":"))
        flag = " **ERROR**" if e.is_error else ""
        text = e.text.strip().replace("\n", "\n    ")
        return f"- `{e.t:7.2f}s` **{e.name}**`{args}`{flag}\n    {text}"
    if e.kind == "feedback":
        return f"- `{e.t:7.2f}s` _controller {e.name}_: `{json.dumps(e.data, separators=(',', ':'))}`"
    if e.kind == "turn":
        return f"- `{e.t:7.2f}s` turn: {e.text.strip()[:2000]}"
    return f"- `{e.t:7.2f}s` {e.kind}: {e.text.strip()[:2000]}"


def case_markdown(r: Rollout, sigs: list[str], frames: list[str]) -> str:
    verdict = "SUCCESS" if r.success else "FAILURE"
    lines = [
        f"# {r.case.key}: {verdict}",
        "",
        f"- instruction: {r.instruction}",
        f"- harness commit: `{r.harness_commit[:12]}`",
        f"- exit reason: `{r.exit_reason.value}`; signatures: {', '.join(sigs)}",
        f"- {r.tool_calls} tool calls, {r.turns} turns, {r.wall_s:.1f} s, "
        f"{r.usage.total_tokens} tokens",
    ]
    if r.error:
        lines += ["", "## Error", "", "```", r.error.strip()[-3000:], "```"]
    lines += ["", "## Timeline", ""]
    lines += [_fmt_event(e) for e in r.timeline]
    if frames:
        lines += ["", "## Frames", ""] + [f"![frame]({f})" for f in frames]
    return "\n".join(lines) + "\n"


def _redacted(r: Rollout, red: Redactor) -> Rollout:
    """``r`` with every text the harness or agent produced redacted."""
    timeline = tuple(e.model_copy(update={
        "text": red.text(e.text), "name": red.text(e.name) if e.name else e.name,
        "arguments": red.json(e.arguments), "data": red.json(e.data)}) for e in r.timeline)
    return r.model_copy(update={"timeline": timeline, "instruction": red.text(r.instruction),
                                "error": red.text(r.error) if r.error else r.error})


def build_evidence(evaluation: Evaluation, run_dir: Path, out: Path,
                   redactor: Redactor | None = None) -> dict[str, Any]:
    """Write the manifest for ``evaluation`` under ``out`` and return it (redacted, as written).

    Args:
        redactor: default: the process's (:func:`hevo.core.redact.default`).
    """
    red = redactor or default()
    root = Path(os.path.abspath(run_dir))
    if out.exists():
        shutil.rmtree(out)
    (out / "cases").mkdir(parents=True)
    cases: list[dict[str, Any]] = []
    counts: Counter[str] = Counter()
    for r in evaluation.rollouts:
        sigs = signatures(r)
        counts.update(s for s in sigs if s != "success")
        r = _redacted(r, red)  # before the pages cut texts: a cut could split a secret
        linked = []
        for f in r.frames:
            src = Path(os.path.abspath(run_dir / f))
            if root not in src.parents or src.is_symlink():  # a record names only its own frames
                continue
            dst = out / "frames" / r.case.slug / src.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src, dst)
            except OSError:
                try:
                    shutil.copyfile(src, dst)
                except OSError:
                    continue
            linked.append(os.path.relpath(dst, out / "cases"))
        (out / "cases" / f"{r.case.slug}.md").write_text(red.text(case_markdown(r, sigs, linked)))
        cases.append({
            "case": r.case.key, "task": r.case.task, "seed": r.case.seed,
            "success": r.success, "exit_reason": r.exit_reason.value, "signatures": sigs,
            "tool_calls": r.tool_calls, "turns": r.turns, "wall_s": r.wall_s,
            "tokens": r.usage.total_tokens, "instruction": r.instruction,
            "page": f"cases/{r.case.slug}.md",
            "frames": [os.path.relpath(out / "cases" / p, out) for p in linked],
            "timeline": [e.model_dump(mode="json", exclude_defaults=True) for e in r.timeline],
        })
    manifest = {
        "harness_commit": evaluation.harness_commit,
        "case_set": evaluation.case_set,
        "successes": evaluation.successes,
        "n": evaluation.n,
        "signature_counts": dict(counts.most_common()),
        "signature_meanings": {k: SIGNATURES[k] for k in counts if k in SIGNATURES},
        "cases": cases,
    }
    manifest = dict(red.json(manifest))
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    idx = [
        f"# Evidence: harness `{evaluation.harness_commit[:12]}` on {evaluation.n} cases",
        "",
        f"{evaluation.successes}/{evaluation.n} successes. Failure signatures:",
        "",
    ]
    idx += [f"- `{k}` x{v}: {SIGNATURES.get(k, '')}" for k, v in counts.most_common()]
    idx += ["", "| case | verdict | exit | signatures | calls |", "|---|---|---|---|---|"]
    idx += [f"| [{c['case']}]({c['page']}) | {'ok' if c['success'] else 'fail'} | "
            f"{c['exit_reason']} | {', '.join(c['signatures'])} | {c['tool_calls']} |"
            for c in cases]
    (out / "README.md").write_text(red.text("\n".join(idx) + "\n"))
    return manifest
