"""Optimizer ``claude``: Claude Code revises the harness in the challenger's worktree.

``claude -p`` (``stream-json``) runs in hevo's sandbox (see :mod:`._agentic`: only the worktree and
its home writable, the evidence readable, its API key the only secret) with the worktree as its
working directory, edits with its own tools (Read, Edit, Write, ...; edits accepted without
prompting, ``--permission-mode acceptEdits``), reads the evidence through ``--add-dir``, has no
MCP servers, telemetry and non-essential traffic off, and a ``CLAUDE_CONFIG_DIR`` kept under the
run directory so that repair tries (and, with ``session: campaign``, later rounds) resume the
same session (``--resume``). Its shell runs in the same sandbox; narrow ``allowed_tools`` (e.g.
``Bash(python -m pytest *)``) to narrow it further. See :mod:`._agentic` for the instructions,
the repair loop and how the commit is landed.
"""

from __future__ import annotations

from pathlib import Path

from hevo.core.sandbox import SandboxPolicy
from hevo.plugins.agents._cli import CliProcess, api_key, find_binary, wait_for_exit
from hevo.plugins.agents.claude import ClaudeEvents, ClaudeSettings
from pydantic import Field

from ._agentic import AgenticOptimizer, AgenticSettings, CliRun


class ClaudeOptimizer(AgenticOptimizer):
    """Claude Code as the optimizer agent."""

    name = "claude"
    cli = "claude"

    class Config(ClaudeSettings, AgenticSettings):
        allowed_tools: list[str] = Field(
            default_factory=lambda: ["Read", "Edit", "Write", "Glob", "Grep", "Bash"],
            description=("Tools Claude Code may use without asking (`--allowedTools`; rules "
                         "such as `Bash(git diff *)` narrow one). Anything else is denied."))
        disallowed_tools: list[str] = Field(
            default_factory=lambda: ["WebFetch", "WebSearch"],
            description="Tools Claude Code may not use (`--disallowedTools`).")
        max_turns: int = Field(200, ge=1, le=100000,
                               description="`--max-turns` of one proposal attempt.")

    config: Config

    def preflight(self) -> None:
        find_binary(self.config.binary, "claude")
        api_key(self.config.api_key_env, "claude")

    def binary(self) -> str:
        return find_binary(self.config.binary, "claude")

    def argv(self, binary: str, evidence_dir: Path, resume: str | None) -> list[str]:
        c = self.config
        args = [binary, *c.common_args(), "--permission-mode", "acceptEdits",
                "--strict-mcp-config", "--add-dir", str(evidence_dir),
                "--max-turns", str(c.max_turns)]
        if c.allowed_tools:
            args += ["--allowedTools", ",".join(c.allowed_tools)]
        if c.disallowed_tools:
            args += ["--disallowedTools", ",".join(c.disallowed_tools)]
        if resume:
            args += ["--resume", resume]
        return [*args, *c.extra_args]

    def run_cli(self, prompt: str, *, worktree: Path, evidence_dir: Path, home: Path,
                attempt_dir: Path, resume: str | None, deadline: float,
                policy: SandboxPolicy) -> CliRun:
        c = self.config
        binary = self.binary()
        env = c.base_env(binary, home, 600.0)
        events = ClaudeEvents(None, c.use_cli_cost, server=None)
        cli = CliProcess(self.argv(binary, evidence_dir, resume), cwd=worktree, env=env,
                         stdin_text=prompt, transcript=attempt_dir / "transcript.jsonl",
                         stderr_path=attempt_dir / "stderr.txt", policy=policy)
        try:
            finished = wait_for_exit(cli, events, deadline)
        finally:
            cli.kill()
            cli.close()
        res = events.result or {}
        errors = list(events.errors)
        final = str(res.get("result") or "") if not res.get("is_error") else ""
        if res.get("subtype") == "error_max_turns":
            errors.append(f"Claude Code stopped at its turn limit of {c.max_turns} (max_turns)")
            final = ""
        if finished and events.result is None:
            errors.append(f"claude exited with code {cli.returncode} without a result: "
                          f"{cli.stderr_tail(600) or 'no output'}")
        if cli.overflow:
            errors.append(f"{self.cli} printed more than {cli.max_output_bytes >> 20} MiB; "
                          "it was stopped")
        return CliRun(usage=events.final_usage, final_message=final,
                      session_id=events.session_id or resume, errors=errors,
                      exit_code=cli.returncode, timed_out=not finished,
                      detail={"turns": res.get("num_turns", events.turns),
                              "tool_uses": [t.get("name") for t in events.tool_uses],
                              "permission_denials": len(res.get("permission_denials") or [])})
