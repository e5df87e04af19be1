"""What the CLI optimizers (Codex, Claude Code) share: the instructions, the run, the commit.

Each proposal runs the CLI in the challenger's worktree (a checkout of the champion) with read
access to the evidence manifest and the rejected log, instructed as in the paper (find one
systemic, task-general failure mechanism in the full trajectories, make one coherent change, run
the harness's tests, never touch protected paths). The instructions are a template
(``templates/optimizer.md``, ``string.Template`` syntax) that a spec can replace. On a repair try
the gate's reasons are added and, by default, the CLI resumes the session of the round's first
try, so it knows what it did. After the run hevo lands the work as exactly one commit on top of
the champion (the agent's own commits are squashed into it; uncommitted edits are committed),
with the first line of the agent's final message as the subject. The gate then judges it.

Per attempt the transcript (the CLI's JSONL events), the prompt and stderr are kept under
``ProposalRequest.transcript_dir``; the proposal carries the token usage.

The CLI runs in a sandbox (:mod:`hevo.core.sandbox`, the spec's ``sandbox:`` section): it can
write only its workspace (``request.worktree``) and its own home (kept under the run directory
for the session's resume), read the evidence and the rejected log, reach the network (its model
API) and nothing of the results directory, spec, journal, cache or held-out cases; its
environment is hevo's allowlist plus its own API key. Its whole process tree ends with the
attempt.
"""

from __future__ import annotations

import abc
import json
import os
import re
import shutil
import string
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from hevo.core import GateError, Optimizer, PluginConfig, Proposal, ProposalRequest, Usage
from hevo.core.sandbox import SandboxPolicy, policy_from_spec, read_untrusted
from hevo.plugins.agents._cli import binary_paths
from pydantic import Field

TEMPLATE = Path(__file__).parent / "templates" / "optimizer.md"

#: files a test run leaves behind that never belong in a challenger
JUNK = ("__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache")


class AgenticSettings(PluginConfig):
    """Settings every CLI optimizer has."""

    instructions: str | None = Field(None, description=(
        "The optimizer's instructions, replacing the shipped template "
        "(`string.Template` syntax: $worktree, $champion, $champion_short, $evidence_dir, "
        "$n, $successes, $signature_summary, $rejected_log, $rejected_file, $protected_paths, "
        "$test_command, $round, $attempt, $repair)."))
    instructions_file: str | None = Field(None, description=(
        "A file holding the instructions template (absolute, or relative to where hevo runs); "
        "`instructions` wins when both are given."))
    time_limit_s: float = Field(3600.0, gt=0, le=86400, description=(
        "Wall-clock limit of one proposal attempt; the CLI's process tree is killed after it "
        "and the attempt fails."))
    session: Literal["attempt", "round", "campaign"] = Field("round", description=(
        "Which tries share one CLI session: each `attempt` is fresh; repairs resume the "
        "`round`'s session; or one persistent session for the whole `campaign` (the paper's "
        "setting; its context grows and the CLI compacts it)."))
    test_command: str | None = Field(None, description=(
        "The command the agent is told runs the harness's tests (default: pytest on the "
        "manifest's tests folder with this Python)."))
    rejected_limit: int = Field(20, ge=0, le=1000, description=(
        "Most recent rejected challengers shown inline (all are in the rejected-log file)."))


@dataclass
class CliRun:
    """What one CLI run produced."""

    usage: Usage = field(default_factory=Usage)
    final_message: str = ""
    session_id: str | None = None
    errors: list[str] = field(default_factory=list)
    exit_code: int | None = None
    timed_out: bool = False
    detail: dict[str, Any] = field(default_factory=dict)


class AgenticOptimizer(Optimizer):
    """Base of the CLI optimizers: subclasses say how to run their CLI once."""

    cli: ClassVar[str] = ""
    config: Any

    @abc.abstractmethod
    def run_cli(self, prompt: str, *, worktree: Path, evidence_dir: Path, home: Path,
                attempt_dir: Path, resume: str | None, deadline: float,
                policy: SandboxPolicy) -> CliRun:
        """Run the CLI once in ``worktree`` (its home folder ``home``) under ``policy`` (what
        :meth:`sandbox_policy` gives), resuming session ``resume`` if given; write its
        transcript under ``attempt_dir``."""

    @abc.abstractmethod
    def binary(self) -> str:
        """The CLI's executable (raises the install hint when it is missing)."""

    def sandbox_policy(self, request: ProposalRequest, home: Path,
                       rejected_file: Path) -> SandboxPolicy:
        """The CLI's sandbox: the workspace and its home writable, the evidence and the
        rejected log readable, the host's network, the spec's limits. Its environment and cwd
        are set by :meth:`run_cli`."""
        ro = [str(request.evidence_dir.resolve()), str(rejected_file.resolve()),
              *binary_paths(self.binary())]
        rw = [str(request.worktree.resolve()), str(home.resolve())]
        # the spec's sandbox section: its mode and limits (the paths and network are ours)
        return policy_from_spec(dict(request.sandbox), ro_binds=tuple((p, p) for p in ro),
                                rw_binds=tuple((p, p) for p in rw), network="host",
                                wall_s=None)

    def preflight(self) -> None:
        """Fail now, with the fix, if the CLI or the API key is missing."""

    # ------------------------------------------------------------------ the proposal
    def propose(self, request: ProposalRequest) -> Proposal:
        c = self.config
        run_dir = _run_dir(request)
        attempt_dir = (request.transcript_dir or Path(_tmpdir()) / "optimizer") / \
            f"attempt-{request.attempt}"
        attempt_dir.mkdir(parents=True, exist_ok=True)
        home_root = (run_dir / "optimizer" if run_dir else attempt_dir.parent) / f"{self.cli}-home"
        home_root.mkdir(parents=True, exist_ok=True)
        # hevo's own state lives beside the home, never in it: the home is the CLI's to write
        # (a link planted there would turn this write into one of the journal)
        state_file = home_root.parent / f"{self.cli}-session.json"
        state = _read_json(state_file)
        same_round = request.attempt > 1 and state.get("round") == request.round
        resume = state.get("id") if c.session == "campaign" or (
            c.session == "round" and same_round) else None

        rejected_file = attempt_dir / "rejected.md"
        rejected_file.write_text(_rejected_markdown(request, limit=None))
        prompt = self.render(request, rejected_file)
        (attempt_dir / "prompt.md").write_text(prompt)
        policy = self.sandbox_policy(request, home_root, rejected_file)
        deadline = time.monotonic() + c.time_limit_s
        t0 = time.monotonic()
        run = self.run_cli(prompt, worktree=request.worktree, evidence_dir=request.evidence_dir,
                           home=home_root, attempt_dir=attempt_dir, resume=resume,
                           deadline=deadline, policy=policy)
        if run.session_id:
            state_file.write_text(json.dumps({"id": run.session_id, "round": request.round}))
        detail = {"cli": self.cli, "attempt": request.attempt, "resumed": resume,
                  "sandbox": policy.mode,
                  "session_id": run.session_id, "exit_code": run.exit_code,
                  "wall_s": round(time.monotonic() - t0, 3), "errors": run.errors[-5:],
                  **run.detail}
        (attempt_dir / "result.json").write_text(json.dumps(
            {**detail, "usage": run.usage.model_dump(), "final_message": run.final_message},
            indent=1))
        transcript = attempt_dir / "transcript.jsonl"
        rel = os.path.relpath(transcript, run_dir) if run_dir else str(transcript)
        if run.timed_out:
            raise GateError(f"the {self.cli} optimizer did not finish within "
                            f"{c.time_limit_s:g} s (time_limit_s); its edits are left in the "
                            "worktree for the next try")
        if run.errors and not run.final_message:
            raise GateError(f"the {self.cli} optimizer failed: {run.errors[-1]}")
        subject, body = commit_message(run.final_message, request.round, self.cli)
        commit = land_commit(request.worktree, request.champion, subject, body)
        detail["commit"] = commit
        return Proposal(message=(subject + ("\n\n" + body if body else "")), usage=run.usage,
                        transcript=rel, detail=detail)

    # ------------------------------------------------------------------ instructions
    def template(self) -> str:
        c = self.config
        if c.instructions:
            return str(c.instructions)
        if c.instructions_file:
            path = Path(c.instructions_file).expanduser()
            try:
                return path.read_text()
            except OSError as e:
                raise GateError(f"instructions_file {path}: {e}") from e
        return TEMPLATE.read_text()

    def render(self, request: ProposalRequest, rejected_file: Path) -> str:
        c = self.config
        manifest = _read_json(request.evidence_dir / "manifest.json")
        counts = manifest.get("signature_counts") or {}
        sigs = ", ".join(f"`{k}` x{v}" for k, v in counts.items()) or "none"
        repair = ""
        if request.repair:
            reasons = "\n".join(f"- {r.strip()}" for r in request.repair)
            repair = (f"\n## This is repair try {request.attempt}\n\nThe previous change (it is "
                      "in the working tree now) did not pass the gate:\n\n"
                      f"{reasons}\n\nRepair it so that it passes: keep it one coherent change "
                      "on top of the champion, fix the cause the gate names, run the tests "
                      "again, and end with the commit message as your first line.\n")
        values = {
            "worktree": str(request.worktree),
            "champion": request.champion,
            "champion_short": request.champion[:12],
            "evidence_dir": str(request.evidence_dir),
            "n": str(manifest.get("n", "?")),
            "successes": str(manifest.get("successes", "?")),
            "signature_summary": sigs,
            "rejected_log": _rejected_markdown(request, limit=c.rejected_limit,
                                               file=rejected_file),
            "rejected_file": str(rejected_file),
            "protected_paths": ", ".join(f"`{p}`" for p in request.protected_paths) or
                               "(none besides hevo's own files)",
            "test_command": c.test_command or default_test_command(request.worktree),
            "round": str(request.round),
            "attempt": str(request.attempt),
            "repair": repair,
        }
        return string.Template(self.template()).safe_substitute(values)


# --------------------------------------------------------------------------- helpers


def default_test_command(worktree: Path) -> str:
    tests = "tests"
    try:
        import yaml

        m = yaml.safe_load((worktree / "harness.yaml").read_text()) or {}
        tests = str(m.get("tests") or "tests")
    except (OSError, ValueError, ImportError):
        pass
    return f"{sys.executable} -m pytest -q -p no:cacheprovider {tests}"


def _rejected_markdown(request: ProposalRequest, limit: int | None,
                       file: Path | None = None) -> str:
    entries = list(request.rejected)
    if not entries:
        return "(none yet)"
    shown = entries if limit is None else entries[-limit:] if limit else []
    lines = []
    for e in shown:
        score = (f"; {e.successes} vs the champion's {e.champion_successes}"
                 if e.successes is not None else "")
        lines.append(f"- round {e.round}, `{(e.commit or 'no commit')[:12]}`: "
                     f"{e.summary or '(no summary)'} — rejected: {e.reason}{score}")
    if file is not None and len(shown) < len(entries):
        lines.append(f"- ... {len(entries) - len(shown)} older entries in `{file}`")
    return "\n".join(lines) if lines else f"(see `{file}`)"


def commit_message(final: str, round_: int, cli: str) -> tuple[str, str]:
    """Subject (first non-empty line of the agent's final message, markdown stripped, at most
    72 characters) and body (the rest)."""
    lines = [ln.rstrip() for ln in final.strip().splitlines()]
    while lines and not lines[0].strip():
        lines.pop(0)
    subject = ""
    if lines:
        subject = re.sub(r"^(#+\s*|[*_`>\-]+\s*)+", "", lines[0]).strip().strip("*_`").strip()
        subject = re.sub(r"^(commit( message)?:\s*)", "", subject, flags=re.I).strip()
    if not subject:
        subject = f"round {round_}: harness change by the {cli} optimizer"
    if len(subject) > 72:
        subject = subject[:69].rstrip() + "..."
    body = "\n".join(lines[1:]).strip()
    return subject, body[:4000]


def _git(wt: Path, *args: str, check: bool = True) -> str:
    from hevo.core.harness import git

    return git(wt, *args, check=check)


def land_commit(worktree: Path, champion: str, subject: str, body: str) -> str | None:
    """Make the worktree's work exactly one commit whose parent is ``champion``: commit
    uncommitted edits, squash the agent's own commits. Returns the commit, or None when nothing
    changed. A HEAD that no longer descends from the champion is left for the gate to reject."""
    _remove_junk(worktree)
    head = _git(worktree, "rev-parse", "HEAD")
    from hevo.core.harness import git_run

    descends = git_run(worktree, "merge-base", "--is-ancestor", champion, head,
                       check=False).returncode == 0
    if not descends:
        return head
    dirty = bool(_git(worktree, "status", "--porcelain"))
    n = int(_git(worktree, "rev-list", "--count", f"{champion}..{head}"))
    if not dirty and n == 0:
        return None
    if not dirty and n == 1:
        return head
    msg = subject + ("\n\n" + body if body else "")
    if n:  # the agent committed itself, and then edited more or committed again
        msg += f"\n\n(hevo squashed the optimizer's {n} commit(s) and later edits into one)"
        _git(worktree, "reset", "-q", "--soft", champion)
    _git(worktree, "add", "-A")
    if not _git(worktree, "diff", "--cached", "--name-only"):
        return None if not n else _git(worktree, "rev-parse", "HEAD")
    _git(worktree, "commit", "-q", "--no-verify", "-m", msg)
    return _git(worktree, "rev-parse", "HEAD")


def _remove_junk(worktree: Path) -> None:
    """Untracked caches a test run leaves (never part of a challenger)."""
    out = _git(worktree, "status", "--porcelain", "--untracked-files=all", "--ignored=no")
    for line in out.splitlines():
        if not line.startswith("?? "):
            continue
        rel = line[3:].strip().strip('"')
        parts = Path(rel).parts
        for i, part in enumerate(parts):
            if part in JUNK or part.endswith(".pyc"):
                target = worktree.joinpath(*parts[: i + 1])
                if target.is_dir():
                    shutil.rmtree(target, ignore_errors=True)
                else:
                    target.unlink(missing_ok=True)
                break


def _run_dir(request: ProposalRequest) -> Path | None:
    """The campaign's run directory (it holds ``journal.jsonl``), if the request is from one."""
    for start in (request.transcript_dir, request.evidence_dir):
        if start is None:
            continue
        for p in (start, *start.parents):
            if (p / "journal.jsonl").exists() or (p / "spec.json").exists():
                return p
    return None


def _read_json(path: Path) -> dict[str, Any]:
    data = read_untrusted(path, 1 << 20)
    try:
        v = json.loads(data) if data is not None else {}
    except ValueError:
        return {}
    return v if isinstance(v, dict) else {}


def _tmpdir() -> str:
    import tempfile

    return tempfile.mkdtemp(prefix="hevo-optimizer-")
