"""Task agent ``claude``: Claude Code (``claude -p``, ``stream-json``) operating the robot over MCP.

Each rollout serves the harness's tools on a loopback MCP endpoint that takes only the rollout's
bearer token, and runs ``claude -p`` with only that server (``--strict-mcp-config``; the token in
its ``headers``, in a config file only this rollout can read, never on the command line), no
built-in tools, only the harness's tools allowed, a turn limit, the spec's model and effort,
telemetry and non-essential traffic off, and a private ``CLAUDE_CONFIG_DIR``. Its environment is
hevo's allowlist plus its own settings and API key: no other variable of the caller's. It runs in
the rollout's sandboxed agent process (network: the host's, for the model API). The rollout's
time limit holds for the whole process tree. Its
``stream-json`` events become the timeline: each assistant message (one model response: its text
and thinking) is a turn, a permission denial or an API error is an error, and the final ``result``
event carries the token usage and Claude Code's own cost estimate. Tool calls are recorded by the
session as they run.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from hevo.core import ExitReason, PluginConfig, PluginError, TaskAgent, Usage
from pydantic import Field

from ._cli import (
    DEFAULT_TASK_PROMPT,
    AgentCliError,
    api_key,
    binary_paths,
    cli_env,
    clip,
    find_binary,
    passed_env,
    private_dir,
    prompt_for,
    run_task_cli,
    usage_of,
)

if TYPE_CHECKING:
    from hevo.core import AgentSession

Effort = Literal["low", "medium", "high", "xhigh", "max"]


class ClaudeSettings(PluginConfig):
    """Settings shared by the Claude Code task agent and the Claude Code optimizer."""

    model: str = Field("opus", min_length=1, description=(
        "Model (`--model`): an alias such as `opus` or `sonnet`, or a full model name. Use the "
        "full name when the spec's price table should apply."))
    effort: Effort | None = Field(None, description="`--effort` (null: Claude Code's default).")
    base_url: str | None = Field(None, description=(
        "Messages API base URL (ANTHROPIC_BASE_URL; Claude Code POSTs `{base_url}/v1/messages`). "
        "Null: Anthropic's API."))
    api_key_env: str | None = Field("ANTHROPIC_API_KEY", description=(
        "Environment variable holding the API key (passed on as ANTHROPIC_API_KEY); null for an "
        "endpoint that needs none."))
    binary: str | None = Field(None, description=(
        "The claude executable (default: `claude` on PATH; install with "
        "`npm install -g @anthropic-ai/claude-code@2.1.346`)."))
    bare: bool = Field(False, description=(
        "`--bare`: no hooks, plugins, CLAUDE.md discovery, auto-memory or background prefetches, "
        "and Claude Code's minimal system prompt. Off by default: the agent runs unmodified, "
        "isolated by its private config folder instead."))
    env: dict[str, str] = Field(default_factory=dict, description=(
        "Extra environment variables for Claude Code (e.g. CLAUDE_CODE_MAX_OUTPUT_TOKENS)."))
    pass_env: list[str] = Field(default_factory=list, description=(
        "Names of environment variables passed on to Claude Code (e.g. HTTPS_PROXY). Nothing "
        "else of hevo's environment reaches it but its API key."))
    extra_args: list[str] = Field(default_factory=list,
                                  description="More arguments for `claude -p`, verbatim.")
    use_cli_cost: bool = Field(True, description=(
        "Take Claude Code's own cost estimate (`total_cost_usd`) as the run's cost."))
    max_retries: int = Field(4, ge=0, le=100, description=(
        "Times Claude Code retries a failed API request (rate limits, 5xx) with backoff "
        "(CLAUDE_CODE_MAX_RETRIES)."))

    def key_env(self) -> dict[str, str]:
        """Claude Code's API key (the only secret it receives) and the passed variables."""
        key = api_key(self.api_key_env, "claude")
        return {**passed_env(self.pass_env), "ANTHROPIC_API_KEY": key or "none"}

    def base_env(self, binary: str, config_dir: Path, tool_timeout_s: float,
                 home: Path | None = None) -> dict[str, str]:
        """The whole environment of a Claude Code run with ``config_dir`` as its config."""
        extra = {
            **self.key_env(),
            "CLAUDE_CONFIG_DIR": str(config_dir),
            "DISABLE_TELEMETRY": "1",
            "DISABLE_AUTOUPDATER": "1",
            "DISABLE_ERROR_REPORTING": "1",
            "DISABLE_BUG_COMMAND": "1",
            "CLAUDE_CODE_DISABLE_NONESSENTIAL_TRAFFIC": "1",
            "ENABLE_TOOL_SEARCH": "false",
            "CLAUDE_CODE_MAX_RETRIES": str(self.max_retries),
            "MCP_TIMEOUT": "30000",
            "MCP_TOOL_TIMEOUT": str(int(max(60.0, tool_timeout_s) * 1000)),
            "NO_COLOR": "1",
        }
        if home is not None:
            extra["HOME"] = str(home)
        if self.base_url:
            extra["ANTHROPIC_BASE_URL"] = self.base_url.rstrip("/")
        return cli_env(binary, {**extra, **self.env})

    def common_args(self) -> list[str]:
        args = ["-p", "--output-format", "stream-json", "--verbose", "--model", self.model,
                "--permission-prompts", "none"]
        if self.effort:
            args += ["--effort", self.effort]
        if self.bare:
            args.append("--bare")
        return args


class ClaudeEvents:
    """Turns ``claude -p --output-format stream-json`` events into a session's timeline and a
    usage total. With no session it only collects (the optimizer's transcript)."""

    def __init__(self, session: AgentSession | None = None, use_cli_cost: bool = True,
                 server: str | None = "hevo") -> None:
        self.session = session
        self.use_cli_cost = use_cli_cost
        self.server = server
        self.usage = Usage()
        self.result: dict[str, Any] | None = None
        self.session_id: str | None = None
        self.errors: list[str] = []
        self.messages: list[str] = []
        self.turns = 0
        self.tool_uses: list[dict[str, Any]] = []
        self._mid: str | None = None
        self._texts: list[str] = []
        self._flushed = False
        self._msg_usage: dict[str, dict[str, Any]] = {}

    def _error(self, text: str) -> None:
        self.errors.append(text)
        if self.session is not None:
            self.session.record_error(f"claude: {text}")

    def flush(self) -> None:
        """Record the current assistant message as a model turn (once)."""
        if self._mid is not None and not self._flushed:
            self.turns += 1
            if self.session is not None:
                self.session.record_turn("\n\n".join(t for t in self._texts if t))
            self._flushed = True

    def __call__(self, ev: dict[str, Any]) -> None:
        t = ev.get("type")
        if t == "system":
            self._system(ev)
        elif t == "assistant" and (ev.get("is_api_error_message") or ev.get("error")):
            self.flush()
            texts = [b.get("text", "") for b in (ev.get("message") or {}).get("content") or []
                     if isinstance(b, dict)]
            self._error(f"API error {ev.get('api_error_status') or ev.get('error')}: "
                        f"{clip(' '.join(texts), 500)}")
        elif t == "assistant":
            self._assistant(ev.get("message") or {})
        elif t == "result":
            self.flush()
            self._result(ev)

    def _system(self, ev: dict[str, Any]) -> None:
        sub = ev.get("subtype")
        if sub == "init":
            self.session_id = ev.get("session_id")
            for srv in ev.get("mcp_servers") or []:
                if self.server and srv.get("name") == self.server and \
                        srv.get("status") != "connected":
                    self._error(f"MCP server {self.server} is {srv.get('status')}")
        elif sub in ("api_error", "api_retry", "error"):
            info = {k: v for k, v in ev.items()
                    if k not in ("type", "subtype", "session_id", "uuid", "written_at")}
            self._error(f"{sub}: {clip(json.dumps(info), 500)}")

    def _assistant(self, msg: dict[str, Any]) -> None:
        mid = msg.get("id") or ""
        if mid != self._mid:
            self.flush()
            self._mid, self._texts, self._flushed = mid, [], False
        if isinstance(msg.get("usage"), dict):
            self._msg_usage[mid] = msg["usage"]
        for block in msg.get("content") or []:
            typ = block.get("type")
            if typ == "text":
                text = str(block.get("text", "")).strip()
                self.messages.append(text)
                if self._flushed:  # text after this message's tool calls
                    if self.session is not None:
                        self.session.record_message(text)
                else:
                    self._texts.append(text)
            elif typ == "thinking":
                self._texts.append(str(block.get("thinking", "")).strip())
            elif typ == "tool_use":
                self.tool_uses.append({"name": block.get("name"), "input": block.get("input")})
                self.flush()  # the call runs next: the turn goes first on the timeline

    def _result(self, ev: dict[str, Any]) -> None:
        self.result = ev
        u = ev.get("usage") or {}
        self.usage = self._usage(u, float(ev.get("total_cost_usd") or 0.0))
        for d in ev.get("permission_denials") or []:
            self._error(f"permission denied for {d.get('tool_name')}: "
                        f"{clip(json.dumps(d.get('tool_input')), 300)}")
        if ev.get("is_error") and ev.get("subtype") != "error_max_turns" and \
                ev.get("terminal_reason") != "api_error":  # already recorded
            detail = ev.get("result") or "; ".join(map(str, ev.get("errors") or [])) or \
                ev.get("subtype")
            self._error(f"run failed ({ev.get('subtype')}): {clip(str(detail), 1000)}")

    def _usage(self, u: dict[str, Any], cost: float) -> Usage:
        read = int(u.get("cache_read_input_tokens") or 0)
        created = int(u.get("cache_creation_input_tokens") or 0)
        details = u.get("output_tokens_details") or {}
        return usage_of(int(u.get("input_tokens") or 0) + read + created, read,
                        int(u.get("output_tokens") or 0), int(details.get("thinking_tokens") or 0),
                        cost if self.use_cli_cost else 0.0)

    def partial_usage(self) -> Usage:
        """Usage summed over the messages seen, for a run cut short before its result."""
        total = Usage()
        for u in self._msg_usage.values():
            total = total + self._usage(u, 0.0)
        return total

    @property
    def final_usage(self) -> Usage:
        return self.usage if self.result is not None else self.partial_usage()


class ClaudeAgent(TaskAgent):
    """Claude Code as the task agent."""

    name = "claude"
    requires: ClassVar[tuple[str, ...]] = ("mcp", "uvicorn")
    extra: ClassVar[str] = "mcp"

    class Config(ClaudeSettings):
        max_turns: int | None = Field(None, ge=1, le=10000, description=(
            "`--max-turns` (model turns); null: the rollout's tool-call limit plus 5. The "
            "session's own limit on tool calls applies either way."))
        prompt_template: str = Field(DEFAULT_TASK_PROMPT, min_length=1, description=(
            "The task prompt; `{system_prompt}` is the harness's operating guide, "
            "`{instruction}` the task, `{max_turns}` the tool-call limit."))
        append_system_prompt: str | None = Field(None, description=(
            "Text appended to Claude Code's system prompt (`--append-system-prompt`)."))
        done_grace_s: float = Field(10.0, ge=0, le=600, description=(
            "Seconds Claude Code may still run after the episode ended (for its last message)."))
        home_dir: str | None = Field(None, description=(
            "Folder for the private CLAUDE_CONFIG_DIR of each rollout (default: the system's "
            "temp folder); it is removed after the rollout."))

    config: Config

    network = "host"  # the model API

    def preflight(self) -> None:
        """Fail now, with the fix, if the binary or the API key is missing."""
        find_binary(self.config.binary, "claude")
        api_key(self.config.api_key_env, "claude")

    def sandbox_env(self) -> dict[str, str]:
        """The agent's process gets its key under the spec's variable name, and nothing else."""
        c = self.config
        out = passed_env(c.pass_env)
        try:
            key = api_key(c.api_key_env, "claude")
        except PluginError:  # reported by run(), in the agent's process
            return out
        if c.api_key_env and key is not None:
            out[c.api_key_env] = key
        return out

    def sandbox_paths(self) -> list[tuple[str, bool]]:
        """The binary's folders (a missing binary is reported by :meth:`run`, in the agent's
        process, as the rollout's ``agent_crash``) and the home folder if configured."""
        try:
            paths = [(p, False) for p in binary_paths(find_binary(self.config.binary, "claude"))]
        except PluginError:
            paths = []
        if self.config.home_dir:
            Path(self.config.home_dir).mkdir(parents=True, exist_ok=True)
            paths.append((str(Path(self.config.home_dir).resolve()), True))
        return paths

    @staticmethod
    def mcp_config(path: Path, mcp_url: str, token: str) -> Path:
        """Write the MCP config (the endpoint and its bearer token) readable only by us."""
        mcp = {"mcpServers": {"hevo": {"type": "http", "url": mcp_url,
                                       "headers": {"Authorization": f"Bearer {token}"}}}}
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(mcp, f)
        return path

    def argv(self, binary: str, mcp_config: Path, max_turns: int) -> list[str]:
        c = self.config
        args = [binary, *c.common_args(), "--strict-mcp-config", "--mcp-config", str(mcp_config),
                "--tools", "", "--allowedTools", "mcp__hevo", "--max-turns", str(max_turns),
                "--no-session-persistence"]
        if c.append_system_prompt:
            args += ["--append-system-prompt", c.append_system_prompt]
        return [*args, *c.extra_args]

    def run(self, session: AgentSession) -> None:
        c = self.config
        binary = find_binary(c.binary, "claude")
        max_turns = c.max_turns or session.max_turns + 5
        parent = Path(c.home_dir) if c.home_dir else None
        with private_dir(parent, "hevo-claude-") as home:
            (home / "config").mkdir()
            (home / "work").mkdir()
            env = c.base_env(binary, home / "config", session.time_limit_s, home=home)
            events = ClaudeEvents(session, c.use_cli_cost)

            def launch(url: str, token: str) -> tuple[list[str], dict[str, str]]:
                cfg = self.mcp_config(home / "mcp.json", url, token)
                return self.argv(binary, cfg, max_turns), env

            cli = run_task_cli(session, launch, cwd=home / "work",
                               prompt=prompt_for(session, c.prompt_template), on_event=events,
                               done_grace_s=c.done_grace_s, label="claude")
            events.flush()
        usage = events.final_usage
        session.usage = session.usage + usage
        res = events.result or {}
        session.note(f"claude: {res.get('num_turns', events.turns)} turn(s), "
                     f"{res.get('subtype', 'no result')}, exit code {cli.returncode}",
                     {"usage": usage.model_dump(), "terminal_reason": res.get("terminal_reason"),
                      "stop_reason": res.get("stop_reason")})
        if session.done:
            return
        if res.get("subtype") == "error_max_turns":
            session.end(ExitReason.turn_limit, f"Claude Code's turn limit of {max_turns} reached")
            return
        if events.result is None or (res.get("is_error") and cli.returncode not in (0, None)):
            detail = (events.errors or [cli.stderr_tail() or "no output"])[-1]
            raise AgentCliError(f"claude exited with code {cli.returncode}: {detail}")
