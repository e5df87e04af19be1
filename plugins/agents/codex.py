"""Task agent ``codex``: the OpenAI Codex CLI (``codex exec --json``) operating the robot over MCP.

Each rollout serves the harness's tools on a loopback MCP endpoint (streamable HTTP) that takes
only the rollout's bearer token, runs ``codex exec`` with that server configured (its tools
approved, the token read from ``$HEVO_MCP_TOKEN``), the spec's model and reasoning effort, its
own shell sandboxed read-only, telemetry, analytics and plugins off, and a private ``CODEX_HOME``
so no user configuration, login or history leaks in or out. Its environment is hevo's allowlist
plus its home, the token and its own API key: no other variable of the caller's. It runs in the
rollout's sandboxed agent process (network: the host's, for the model API). The rollout's time
limit holds for the whole process tree. Codex's JSONL events become the rollout's timeline:
``agent_message`` (with any reasoning summary before it) is a model turn, shell commands and file
changes are notes, ``error`` / ``turn.failed`` are errors, ``turn.completed`` carries the token
usage. Tool calls are recorded by the session as they run, so they are not recorded again here.
When the run is cut short (time limit) the usage is read from Codex's own session log.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from hevo.core import PluginConfig, PluginError, TaskAgent, Usage
from hevo.core.sandbox import read_untrusted, walk_untrusted
from pydantic import Field

from ._cli import (
    DEFAULT_TASK_PROMPT,
    TOKEN_ENV,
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
    toml_str,
    usage_of,
)

if TYPE_CHECKING:
    from hevo.core import AgentSession

Effort = Literal["none", "minimal", "low", "medium", "high", "xhigh", "max", "ultra"]
Sandbox = Literal["read-only", "workspace-write", "danger-full-access"]

#: notes Codex prints as errors that are not failures of the run
_BENIGN = ("Model metadata for",)


class CodexSettings(PluginConfig):
    """Settings shared by the Codex task agent and the Codex optimizer."""

    model: str = Field("gpt-5.6-sol", min_length=1, description="Model Codex runs (`-m`).")
    reasoning_effort: Effort | None = Field(
        None, description="`model_reasoning_effort` (null: the model's default).")
    base_url: str = Field("https://api.openai.com/v1", min_length=1, description=(
        "Responses API base URL; Codex POSTs `{base_url}/responses`. Point it at a proxy or a "
        "self-hosted endpoint that speaks the Responses API."))
    api_key_env: str | None = Field("OPENAI_API_KEY", description=(
        "Environment variable holding the API key (sent as a bearer token); null for an "
        "endpoint that needs none."))
    binary: str | None = Field(None, description=(
        "The codex executable (default: `codex` on PATH; install with "
        "`npm install -g @openai/codex@0.172.0`)."))
    pass_env: list[str] = Field(default_factory=list, description=(
        "Names of environment variables passed on to Codex (e.g. HTTPS_PROXY). Nothing else of "
        "hevo's environment reaches it but its API key."))
    disable_features: list[str] = Field(
        default_factory=lambda: ["plugins"],
        description="Codex features to switch off (`--disable NAME`); plugins reach out to "
                    "remote hosts, so they are off by default.")
    config: dict[str, Any] = Field(
        default_factory=dict, description=(
            "Extra Codex config overrides, `key: value` each passed as `-c key=<TOML value>`."))
    extra_args: list[str] = Field(default_factory=list,
                                  description="More arguments for `codex exec`, verbatim.")
    request_max_retries: int = Field(4, ge=0, le=100, description=(
        "Times Codex retries a failed model request (rate limits, 5xx) with backoff."))
    stream_max_retries: int = Field(3, ge=0, le=100, description=(
        "Times Codex reconnects a dropped response stream."))
    stream_idle_timeout_s: float = Field(300.0, gt=0, le=86400, description=(
        "Seconds without a byte on the response stream before Codex treats it as dropped."))

    def provider_args(self) -> list[str]:
        p = "model_providers.hevo"
        args = ["-c", 'model_provider="hevo"', "-c", f'{p}.name="hevo"',
                "-c", f"{p}.base_url={toml_str(self.base_url)}",
                "-c", f'{p}.wire_api="responses"',
                "-c", f"{p}.request_max_retries={self.request_max_retries}",
                "-c", f"{p}.stream_max_retries={self.stream_max_retries}",
                "-c", f"{p}.stream_idle_timeout_ms={int(self.stream_idle_timeout_s * 1000)}"]
        if self.api_key_env:
            args += ["-c", f"{p}.env_key={toml_str(self.api_key_env)}"]
        return args

    def common_args(self) -> list[str]:
        args = ["-m", self.model, *self.provider_args(),
                "-c", 'otel.metrics_exporter="none"', "-c", "analytics.enabled=false"]
        if self.reasoning_effort:
            args += ["-c", f"model_reasoning_effort={toml_str(self.reasoning_effort)}"]
        for feat in self.disable_features:
            args += ["--disable", feat]
        for k, v in self.config.items():
            args += ["-c", f"{k}={json.dumps(v)}"]
        return args

    def key_env(self) -> dict[str, str]:
        """Codex's own API key variable (the only secret it receives) and the passed ones."""
        key = api_key(self.api_key_env, "codex")  # a clear error now rather than a 401 later
        out = passed_env(self.pass_env)
        if self.api_key_env and key is not None:
            out[self.api_key_env] = key
        return out

    def env(self, binary: str, home: Path, extra: dict[str, str] | None = None
            ) -> dict[str, str]:
        """The whole environment of a Codex run with ``home`` as CODEX_HOME."""
        return cli_env(binary, {**self.key_env(), "CODEX_HOME": str(home), "NO_COLOR": "1",
                                **(extra or {})})


class CodexEvents:
    """Turns ``codex exec --json`` events into a session's timeline and a usage total.

    With no session it only collects (the optimizer's transcript)."""

    def __init__(self, session: AgentSession | None = None) -> None:
        self.session = session
        self.usage = Usage()
        self.completed = False
        self.thread_id: str | None = None
        self.errors: list[str] = []
        self.messages: list[str] = []
        self.turns = 0
        self.commands = 0
        self.file_changes: list[str] = []
        self._reasoning: list[str] = []
        self._last_error = ""
        self._repeats = 0

    # timeline writers (no-ops without a session)
    def _turn(self, text: str) -> None:
        self.turns += 1
        if self.session is not None:
            self.session.record_turn(text)

    def _note(self, text: str, data: dict[str, Any] | None = None) -> None:
        if self.session is not None:
            self.session.note(text, data)

    def _error(self, text: str) -> None:
        if text == self._last_error:  # Codex repeats "Reconnecting..." once per retry
            self._repeats += 1
            return
        self._flush_repeats()
        self._last_error = text
        self.errors.append(text)
        if self.session is not None:
            self.session.record_error(f"codex: {text}")

    def _flush_repeats(self) -> None:
        if self._repeats:
            self._note(f"codex repeated the last error {self._repeats} more time(s)")
            self._repeats = 0

    def flush(self) -> None:
        """Record reasoning that no message followed (the run ended or a tool call started)."""
        if self._reasoning:
            self._turn("\n\n".join(self._reasoning))
            self._reasoning = []
        self._flush_repeats()

    def __call__(self, ev: dict[str, Any]) -> None:
        t = ev.get("type")
        if t == "thread.started":
            self.thread_id = ev.get("thread_id")
        elif t == "turn.completed":
            self.flush()
            u = ev.get("usage") or {}
            self.usage = self.usage + usage_of(u.get("input_tokens", 0),
                                               u.get("cached_input_tokens", 0),
                                               u.get("output_tokens", 0),
                                               u.get("reasoning_output_tokens", 0))
            self.completed = True
        elif t == "turn.failed":
            self.flush()
            err = ev.get("error") or {}
            self._error("turn failed: " + str(err.get("message", err)))
        elif t == "error":
            self._error(str(ev.get("message", ev)))
        elif t in ("item.started", "item.completed"):
            self._item(t, ev.get("item") or {})

    def _item(self, phase: str, item: dict[str, Any]) -> None:
        typ = item.get("type")
        if phase == "item.started":
            if typ in ("mcp_tool_call", "command_execution", "file_change", "web_search"):
                self.flush()  # the model turn before this action
            return
        if typ == "reasoning":
            if item.get("text"):
                self._reasoning.append(str(item["text"]).strip())
        elif typ == "agent_message":
            text = str(item.get("text", "")).strip()
            self.messages.append(text)
            parts = [*self._reasoning, text] if text else list(self._reasoning)
            self._reasoning = []
            self._turn("\n\n".join(p for p in parts if p))
        elif typ == "mcp_tool_call":
            # calls that reached the harness are on the timeline already; these did not
            err = item.get("error")
            if err and not item.get("result"):
                msg = err.get("message", err) if isinstance(err, dict) else err
                self._error(f"tool call {item.get('server')}.{item.get('tool')} did not reach "
                            f"the harness: {msg}")
        elif typ == "command_execution":
            self.commands += 1
            self._note(f"codex ran a shell command: {clip(str(item.get('command', '')), 300)} "
                       f"(exit {item.get('exit_code')})",
                       {"command": item.get("command"), "exit_code": item.get("exit_code"),
                        "output": clip(str(item.get("aggregated_output", "")), 1500)})
        elif typ == "file_change":
            paths = [c.get("path", "") for c in item.get("changes", []) if isinstance(c, dict)]
            self.file_changes += paths
            self._note(f"codex changed files: {', '.join(paths)}", {"changes": paths})
        elif typ == "error":
            msg = str(item.get("message", ""))
            if msg.startswith(_BENIGN):
                self._note(f"codex: {msg}")
            else:
                self._error(msg)
        elif typ in ("web_search", "todo_list", "collab_tool_call"):
            self._note(f"codex {typ}", {k: v for k, v in item.items() if k != "id"})


#: the largest session log read for its usage (a bigger one is the CLI's, not Codex's)
SESSION_LOG_LIMIT = 64 << 20


def session_log_usage(home: Path, exclude: frozenset[str] = frozenset()
                      ) -> tuple[Usage, set[str]]:
    """Usage and the ids of the model responses in Codex's session logs under ``home``, less the
    responses in ``exclude``. Codex writes one ``token_usage_record`` per response as it goes, so
    this survives a killed run."""
    total = Usage()
    seen: set[str] = set()
    # the home is the CLI's (untrusted): its links, FIFOs and huge files are never read
    for f in walk_untrusted(home / "sessions"):
        if not (f.name.startswith("rollout-") and f.name.endswith(".jsonl")):
            continue
        data = read_untrusted(f, SESSION_LOG_LIMIT)
        if data is None:
            continue
        lines = data.decode(errors="replace").splitlines()
        for line in lines:
            if '"token_usage_record"' not in line:
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            p = rec.get("payload") or {}
            rid = str(p.get("response_id", f"{f.name}:{len(seen)}"))
            if rec.get("type") != "token_usage_record" or rid in seen or rid in exclude:
                continue
            seen.add(rid)
            u = p.get("usage") or {}
            total = total + usage_of(u.get("input_tokens", 0), u.get("cached_input_tokens", 0),
                                     u.get("output_tokens", 0),
                                     u.get("reasoning_output_tokens", 0))
    return total, seen


class CodexAgent(TaskAgent):
    """The Codex CLI as the task agent (the paper's setting: Codex over MCP tools)."""

    name = "codex"
    requires: ClassVar[tuple[str, ...]] = ("mcp", "uvicorn")
    extra: ClassVar[str] = "mcp"

    class Config(CodexSettings):
        sandbox: Sandbox = Field("read-only", description=(
            "Sandbox of the agent's own shell commands (`-s`). The MCP tools run outside it."))
        prompt_template: str = Field(DEFAULT_TASK_PROMPT, min_length=1, description=(
            "The task prompt; `{system_prompt}` is the harness's operating guide, "
            "`{instruction}` the task, `{max_turns}` the tool-call limit."))
        done_grace_s: float = Field(10.0, ge=0, le=600, description=(
            "Seconds Codex may still run after the episode ended (for its last message)."))
        mcp_startup_timeout_s: float = Field(30.0, gt=0, le=600, description=(
            "Seconds Codex waits for the harness's MCP server to initialise."))
        home_dir: str | None = Field(None, description=(
            "Folder for the private CODEX_HOME of each rollout (default: the system's temp "
            "folder); it is removed after the rollout."))

    config: Config

    network = "host"  # the model API

    def preflight(self) -> None:
        """Fail now, with the fix, if the binary or the API key is missing."""
        find_binary(self.config.binary, "codex")
        api_key(self.config.api_key_env, "codex")

    def sandbox_env(self) -> dict[str, str]:
        """Its own API key, under the spec's variable (a missing key is reported by
        :meth:`run`, in the agent's process)."""
        try:
            return self.config.key_env()
        except PluginError:
            return passed_env(self.config.pass_env)

    def sandbox_paths(self) -> list[tuple[str, bool]]:
        """The binary's folders (a missing binary is reported by :meth:`run`, in the agent's
        process, as the rollout's ``agent_crash``) and the home folder if configured."""
        try:
            paths = [(p, False) for p in binary_paths(find_binary(self.config.binary, "codex"))]
        except PluginError:
            paths = []
        if self.config.home_dir:
            Path(self.config.home_dir).mkdir(parents=True, exist_ok=True)
            paths.append((str(Path(self.config.home_dir).resolve()), True))
        return paths

    def argv(self, binary: str, workdir: Path, mcp_url: str, time_limit_s: float) -> list[str]:
        c = self.config
        m = "mcp_servers.hevo"
        return [binary, "exec", "--json", "--skip-git-repo-check", "--ignore-user-config",
                "--ignore-rules", "-C", str(workdir), "-s", c.sandbox, *c.common_args(),
                "-c", f"{m}.url={toml_str(mcp_url)}",
                "-c", f"{m}.bearer_token_env_var={toml_str(TOKEN_ENV)}",
                "-c", f'{m}.default_tools_approval_mode="approve"',
                "-c", f"{m}.required=true",
                "-c", f"{m}.startup_timeout_sec={c.mcp_startup_timeout_s:g}",
                "-c", f"{m}.tool_timeout_sec={max(60.0, time_limit_s):g}",
                *c.extra_args, "-"]

    def run(self, session: AgentSession) -> None:
        c = self.config
        binary = find_binary(c.binary, "codex")
        parent = Path(c.home_dir) if c.home_dir else None
        with private_dir(parent, "hevo-codex-") as home:
            workdir = home / "work"
            workdir.mkdir()
            events = CodexEvents(session)
            (home / "codex-home").mkdir()

            def launch(url: str, token: str) -> tuple[list[str], dict[str, str]]:
                env = c.env(binary, home / "codex-home", {"HOME": str(home), TOKEN_ENV: token})
                return self.argv(binary, workdir, url, session.time_limit_s), env

            cli = run_task_cli(session, launch, cwd=workdir,
                               prompt=prompt_for(session, c.prompt_template), on_event=events,
                               done_grace_s=c.done_grace_s, label="codex")
            events.flush()
            logged, ids = session_log_usage(home / "codex-home")
            usage = events.usage if events.completed else logged
            session.usage = session.usage + usage
            session.turns = max(session.turns, len(ids))
            session.note(f"codex: {len(ids)} model response(s), exit code {cli.returncode}",
                         {"usage": usage.model_dump(), "from": "turn.completed"
                          if events.completed else "session log"})
        if session.done:
            return
        if cli.returncode not in (0, None, -9, -15) and not events.completed:
            tail = cli.stderr_tail()
            raise AgentCliError(f"codex exited with code {cli.returncode}: "
                                f"{(events.errors or [tail or 'no output'])[-1]}")
        if events.errors and not events.completed:
            raise AgentCliError(f"codex failed: {events.errors[-1]}")
