"""Optimizer ``codex``: the Codex CLI revises the harness in the challenger's worktree.

``codex exec --json`` runs in hevo's sandbox (see :mod:`._agentic`: only the worktree and its home
writable, the evidence readable, its API key the only secret) with the worktree as its working
directory; it edits the worktree with its own tools, ``apply_patch`` and the shell. Telemetry
and plugins are off, and ``CODEX_HOME`` is kept under the run directory so that repair tries
(and, with ``session: campaign``, later rounds) resume the same Codex session. See
:mod:`._agentic` for the instructions, the repair loop and how the commit is landed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from hevo.core.sandbox import SandboxPolicy
from hevo.plugins.agents._cli import CliProcess, find_binary, wait_for_exit
from hevo.plugins.agents.codex import CodexEvents, CodexSettings, session_log_usage
from pydantic import Field

from ._agentic import AgenticOptimizer, AgenticSettings, CliRun


class CodexOptimizer(AgenticOptimizer):
    """Codex as the optimizer agent (the paper's setting)."""

    name = "codex"
    cli = "codex"

    class Config(CodexSettings, AgenticSettings):
        sandbox: Literal["read-only", "workspace-write", "danger-full-access"] | None = Field(
            None, description=(
                "Codex's own sandbox of its shell and edits (`sandbox_mode`). Null: none inside "
                "hevo's sandbox (`danger-full-access`; hevo's bubblewrap is the boundary, and "
                "Codex's own bubblewrap cannot nest in it), `workspace-write` under "
                "`sandbox: {mode: off}`."))

    config: Config

    def preflight(self) -> None:
        from hevo.plugins.agents._cli import api_key

        find_binary(self.config.binary, "codex")
        api_key(self.config.api_key_env, "codex")

    def binary(self) -> str:
        return find_binary(self.config.binary, "codex")

    def argv(self, binary: str, resume: str | None, hevo_sandbox: bool = True) -> list[str]:
        c = self.config
        mode = c.sandbox or ("danger-full-access" if hevo_sandbox else "workspace-write")
        head = [binary, "exec", "resume"] if resume else [binary, "exec"]
        args = [*head, "--json", "--skip-git-repo-check", "--ignore-user-config",
                "--ignore-rules", *c.common_args(), "-c", f'sandbox_mode="{mode}"',
                *c.extra_args]
        return [*args, resume, "-"] if resume else [*args, "-"]

    def run_cli(self, prompt: str, *, worktree: Path, evidence_dir: Path, home: Path,
                attempt_dir: Path, resume: str | None, deadline: float,
                policy: SandboxPolicy) -> CliRun:
        binary = self.binary()
        _, before = session_log_usage(home)
        events = CodexEvents()
        env = self.config.env(binary, home)
        argv = self.argv(binary, resume, hevo_sandbox=policy.mode == "bwrap")
        cli = CliProcess(argv, cwd=worktree, env=env, stdin_text=prompt,
                         transcript=attempt_dir / "transcript.jsonl",
                         stderr_path=attempt_dir / "stderr.txt", policy=policy)
        try:
            finished = wait_for_exit(cli, events, deadline)
        finally:
            cli.kill()
            cli.close()
        events.flush()
        logged, ids = session_log_usage(home, exclude=frozenset(before))
        usage = events.usage if events.completed else logged
        errors = list(events.errors)
        if cli.returncode not in (0, None) and finished and not events.completed:
            errors.append(f"codex exited with code {cli.returncode}: "
                          f"{(events.errors or [cli.stderr_tail(600) or 'no output'])[-1]}")
        if cli.overflow:
            errors.append(f"{self.cli} printed more than {cli.max_output_bytes >> 20} MiB; "
                          "it was stopped")
        return CliRun(usage=usage, final_message=events.messages[-1] if events.messages and
                      events.completed else "", session_id=events.thread_id or resume,
                      errors=errors, exit_code=cli.returncode, timed_out=not finished,
                      detail={"responses": len(ids), "commands": events.commands,
                              "files_changed": sorted(set(events.file_changes))})
