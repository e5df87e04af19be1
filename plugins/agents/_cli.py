"""Shared machinery of the CLI agents (Codex, Claude Code), task agents and optimizers alike.

Finding the binary (with the npm package to install when it is missing), the host folders it needs
inside a sandbox, an environment of hevo's allowlist plus the CLI's own variables (its API key and
nothing else of the caller's), spawning it (in a sandbox of :mod:`hevo.core.sandbox` when given a
policy, else in its own process group), reading a JSONL event stream without blocking, killing
the whole process tree, and the pump loop that serves a rollout's tools over MCP (with the
rollout's bearer token) to a CLI while it runs. Nothing here imports more than the standard
library and hevo's core at import time.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from hevo.core import AgentSession, ExitReason, PluginError, ToolResult, Usage
from hevo.core.sandbox import SYSTEM_DIRS, Sandboxed, SandboxPolicy, base_env

#: npm packages (pinned to the versions hevo is tested with) that provide each CLI
NPM_PACKAGES = {"codex": "@openai/codex@0.172.0", "claude": "@anthropic-ai/claude-code@2.1.346"}


class AgentCliError(RuntimeError):
    """The CLI failed in a way that ends the rollout or the proposal (the model API refused,
    the CLI crashed, the MCP server did not connect)."""


def find_binary(configured: str | None, name: str) -> str:
    """The CLI's executable: ``configured`` (a path or a name on PATH), else ``name`` on PATH."""
    package = NPM_PACKAGES.get(name, name)
    want = configured or name
    found = shutil.which(want) if os.sep not in want else (
        want if os.path.isfile(want) and os.access(want, os.X_OK) else None)
    if found is None:
        where = f"binary {want!r} is not an executable file" if configured else \
            f"no `{name}` on PATH"
        raise PluginError(f"the {name} CLI is not installed ({where}); fix: "
                          f"`npm install -g {package}`, or set `binary:` in the spec's section "
                          "to the executable's path")
    return found


def api_key(env_name: str | None, cli: str) -> str | None:
    """The API key from the environment variable the spec names (None when it names none)."""
    if not env_name:
        return None
    value = os.environ.get(env_name)
    if not value:
        raise PluginError(f"the {cli} agent reads its API key from ${env_name}, which is not set; "
                          f"fix: export {env_name}=..., or set `api_key_env:` to the variable "
                          "that holds the key (null for an endpoint that needs none)")
    return value


def passed_env(names: list[str]) -> dict[str, str]:
    """The host's values of the variables a spec passes on by name (a proxy, say)."""
    return {n: os.environ[n] for n in names if n in os.environ}


def cli_env(binary: str, extra: dict[str, str]) -> dict[str, str]:
    """A CLI's whole environment: hevo's allowlist (:func:`hevo.core.sandbox.base_env`), the
    folders of its binary and of ``node`` on PATH, and ``extra`` (its home, its own API key).
    Nothing else of this process's environment reaches it."""
    env = base_env()
    dirs = [os.path.dirname(binary)]
    node = shutil.which("node")
    if node:
        dirs.append(os.path.dirname(node))
    env["PATH"] = os.pathsep.join(dict.fromkeys([*dirs, *env["PATH"].split(os.pathsep)]))
    env.update(extra)
    return env


def binary_paths(binary: str) -> list[str]:
    """Host folders a CLI needs to run inside a sandbox, beyond the system's: its npm
    ``node_modules`` tree (Codex's native binary is a sibling package) or its folder, and the
    prefix of the ``node`` that runs a script."""
    out: list[str] = []
    for path in (binary, os.path.realpath(binary), shutil.which("node") or ""):
        if not path:
            continue
        real = os.path.realpath(path)
        if any(real == s or real.startswith(s + "/") for s in SYSTEM_DIRS):
            continue
        parts = Path(real).parts
        top = (Path(*parts[: len(parts) - parts[::-1].index("node_modules")])
               if "node_modules" in parts else Path(real).parent)
        if Path(real).name == "node":
            top = Path(real).parent.parent
        out.append(str(top))
    return list(dict.fromkeys(out))


# --------------------------------------------------------------------------- the process


class CliProcess:
    """A CLI started in its own session (process group), or in a sandbox when ``policy`` is
    given (its environment then is ``env`` and its working directory ``cwd``), with its stdout
    read as JSONL.

    Every raw stdout line is appended to ``transcript`` when given; stderr goes to a file whose
    tail :meth:`stderr_tail` returns. The prompt goes in on stdin (from a file, so a long prompt
    never blocks the start).

    What the CLI prints is untrusted and read by a trusted process (the driver, for an optimizer
    CLI): a line longer than ``max_line_bytes`` is dropped, the transcript stops at
    ``max_transcript_bytes``, and after ``max_output_bytes`` of stdout the process is killed
    (``overflow`` is set); ``cut`` counts the bytes dropped.
    """

    def __init__(self, argv: list[str], *, cwd: Path, env: dict[str, str], stdin_text: str = "",
                 transcript: Path | None = None, stderr_path: Path | None = None,
                 policy: SandboxPolicy | None = None, max_line_bytes: int = 16 << 20,
                 max_transcript_bytes: int = 256 << 20,
                 max_output_bytes: int = 2 << 30) -> None:
        self.max_line_bytes = max_line_bytes
        self.max_transcript_bytes = max_transcript_bytes
        self.max_output_bytes = max_output_bytes
        self.read_bytes = 0
        self.transcript_bytes = 0
        self.cut = 0
        self.overflow = False
        self._skipping = False  # inside a line over the bound: drop up to its newline
        self.argv = argv
        self._tmp = tempfile.TemporaryDirectory(prefix="hevo-cli-")
        tmp = Path(self._tmp.name)
        stdin_file = tmp / "prompt.txt"
        stdin_file.write_text(stdin_text)
        self.stderr_path = stderr_path or tmp / "stderr.txt"
        self.stderr_path.parent.mkdir(parents=True, exist_ok=True)
        self._transcript: IO[str] | None = None
        if transcript is not None:
            transcript.parent.mkdir(parents=True, exist_ok=True)
            self._transcript = transcript.open("a")
        self._buf = b""
        self.other_lines: list[str] = []
        self.t0 = time.monotonic()
        self._sandbox: Sandboxed | None = None
        with stdin_file.open("rb") as fin, self.stderr_path.open("wb") as ferr:
            try:
                if policy is not None:
                    self._sandbox = Sandboxed(
                        argv, policy.model_copy(update={"env": env, "cwd": str(cwd)}),
                        stdin=fin, capture=False, stdout=subprocess.PIPE, stderr=ferr)
                    self.proc = self._sandbox.proc
                else:
                    self.proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=fin,
                                                 stdout=subprocess.PIPE, stderr=ferr,
                                                 start_new_session=True)
            except OSError as e:
                self._tmp.cleanup()
                raise AgentCliError(f"could not start {argv[0]}: {e}") from e
            except BaseException:
                self._tmp.cleanup()
                raise
        assert self.proc.stdout is not None
        self._fd = self.proc.stdout.fileno()
        os.set_blocking(self._fd, False)
        self._eof = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self._sandbox.poll() if self._sandbox is not None else self.proc.poll()

    @property
    def returncode(self) -> int | None:
        if self._sandbox is not None:
            return self._sandbox.poll()
        return self.proc.returncode

    def read_events(self, timeout: float = 0.0) -> list[dict[str, Any]]:
        """Events available now (waiting up to ``timeout`` for the first bytes)."""
        if self._eof:
            return []
        if timeout > 0:
            with contextlib.suppress(OSError, ValueError):
                select.select([self._fd], [], [], timeout)
        chunks = []
        got = 0
        while got < self.max_line_bytes:  # a CLI that writes faster than this reads: return
            try:
                data = os.read(self._fd, 65536)
            except BlockingIOError:
                break
            except OSError:
                data = b""
            if not data:
                self._eof = True
                break
            chunks.append(data)
            got += len(data)
        self.read_bytes += got
        if self.read_bytes > self.max_output_bytes and not self.overflow:
            self.overflow = True
            self.kill()
        if not chunks and not (self._eof and self._buf):
            return []
        self._buf += b"".join(chunks)
        lines = self._buf.split(b"\n")
        self._buf = lines.pop()
        if self._skipping and lines:  # the end of a line over the bound
            self.cut += len(lines.pop(0))
            self._skipping = False
        if len(self._buf) > self.max_line_bytes:  # no newline in sight: drop what came
            self.cut += len(self._buf)
            self._buf = b""
            self._skipping = True
        if self._eof and self._buf:
            if not self._skipping:
                lines.append(self._buf)
            self._buf = b""
        events: list[dict[str, Any]] = []
        for raw in lines:
            if len(raw) > self.max_line_bytes:
                self.cut += len(raw)
                continue
            line = raw.decode("utf-8", "replace").strip()
            if not line:
                continue
            if self._transcript is not None and \
                    self.transcript_bytes + len(line) < self.max_transcript_bytes:
                self.transcript_bytes += len(line) + 1
                self._transcript.write(line + "\n")
            elif self._transcript is not None:
                self.cut += len(line) + 1
            try:
                ev = json.loads(line)
            except ValueError:
                self.other_lines = [*self.other_lines[-99:], line[:4000]]
                continue
            if isinstance(ev, dict):
                events.append(ev)
        if self._transcript is not None:
            self._transcript.flush()
        return events

    def kill(self, grace_s: float = 2.0) -> None:
        """End the whole process tree: SIGTERM to the group, SIGKILL after ``grace_s`` (in a
        sandbox: its whole PID namespace, at once)."""
        if self._sandbox is not None:
            self._sandbox.kill()
            return
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                pass
        # children that outlived the leader (MCP servers, shells) go too
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(5)

    def close(self) -> None:
        if self._sandbox is not None:
            self._sandbox.close()
        elif self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._transcript is not None:
            self._transcript.close()
            self._transcript = None
        self._tmp.cleanup()

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            data = self.stderr_path.read_bytes()[-n:]
        except OSError:
            return ""
        return data.decode("utf-8", "replace").strip()


def wait_for_exit(cli: CliProcess, on_event: Callable[[dict[str, Any]], None],
                  deadline: float | None, poll_s: float = 0.1) -> bool:
    """Feed ``cli``'s events to ``on_event`` until it exits; False if ``deadline`` (monotonic)
    passed first (the process is then killed)."""
    while True:
        for ev in cli.read_events(timeout=poll_s):
            on_event(ev)
        if cli.poll() is not None:
            for ev in cli.read_events():
                on_event(ev)
            return True
        if deadline is not None and time.monotonic() >= deadline:
            cli.kill()
            for ev in cli.read_events():
                on_event(ev)
            return False


# --------------------------------------------------------------------------- task-agent runs


class _DrainFirst:
    """The session as the MCP bridge sees it: the CLI's pending events are handled before each
    tool call runs, so a model turn lands on the timeline before the calls it made."""

    def __init__(self, session: AgentSession, drain: Callable[[], None]) -> None:
        self._session = session
        self._drain = drain

    def call(self, name: str, arguments: dict[str, Any] | None = None) -> ToolResult:
        self._drain()
        return self._session.call(name, arguments)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)


def prompt_for(session: AgentSession, template: str) -> str:
    """The task prompt: ``template`` with ``{system_prompt}`` (the harness's operating guide),
    ``{instruction}`` (the task) and ``{max_turns}``."""
    return template.format(system_prompt=session.system_prompt.strip(),
                           instruction=session.instruction.strip(),
                           max_turns=session.max_turns)


DEFAULT_TASK_PROMPT = (
    "{system_prompt}\n\n"
    "# Your task\n\n"
    "{instruction}\n\n"
    "Act only through the tools of the MCP server `hevo`; you have at most {max_turns} tool "
    "calls. When the task is done, or cannot be done, end the episode with its end tool.\n"
)


#: the environment variable that carries the MCP endpoint's bearer token to a CLI
TOKEN_ENV = "HEVO_MCP_TOKEN"


def run_task_cli(session: AgentSession,
                 launch: Callable[[str, str], tuple[list[str], dict[str, str]]], *, cwd: Path,
                 prompt: str, on_event: Callable[[dict[str, Any]], None], done_grace_s: float,
                 label: str) -> CliProcess:
    """Serve ``session``'s tools over MCP, start the CLI (``launch(mcp_url, token)`` gives its
    argv and environment; the token must reach it only through the environment or a private
    file) and pump its tool calls on this thread until it exits, the episode ends (then
    ``done_grace_s`` more for its last words) or the rollout's time runs out, then kill its
    process tree. Requests to the endpoint without the token are refused, and noted on the
    timeline.

    Returns the finished process (closed) for its exit code and stderr. The time limit ends the
    session with ``time_limit``.
    """
    from hevo.core.mcp import ToolBridge

    cli: CliProcess | None = None

    def drain() -> None:
        if cli is not None:
            for ev in cli.read_events():
                on_event(ev)

    bridge = ToolBridge(_DrainFirst(session, drain), name="hevo")  # type: ignore[arg-type]
    url = bridge.serve_http()
    try:
        argv, env = launch(url, bridge.token)
        cli = CliProcess(argv, cwd=cwd, env=env, stdin_text=prompt)
        done_at: float | None = None
        while True:
            drain()
            if cli.poll() is not None:
                break
            left = session.time_left()
            if left <= 0:
                session.end(ExitReason.time_limit,
                            f"rollout time limit of {session.time_limit_s:g} s reached; {label} "
                            "was stopped")
                break
            if session.done:
                done_at = done_at or time.monotonic()
                if time.monotonic() - done_at >= done_grace_s:
                    break
            bridge.pump(timeout=max(0.0, min(0.05, left)))
    finally:
        if cli is not None:
            cli.kill()
            drain()
            cli.close()
        bridge.stop()
        if bridge.refused:
            session.note(f"the MCP endpoint refused {bridge.refused} request(s) that did not "
                         "carry this rollout's token (another process tried to use its tools)",
                         {"refused": bridge.refused, "requests": bridge.refused_calls})
    assert cli is not None
    return cli


# --------------------------------------------------------------------------- helpers


def usage_of(input_tokens: int = 0, cached: int = 0, output: int = 0, reasoning: int = 0,
             cost_usd: float = 0.0) -> Usage:
    return Usage(input_tokens=int(input_tokens), cached_input_tokens=int(cached),
                 output_tokens=int(output), reasoning_tokens=int(reasoning),
                 cost_usd=float(cost_usd))


def toml_str(value: str) -> str:
    """A TOML basic string (for Codex's ``-c key=value`` overrides)."""
    return json.dumps(value)


@contextlib.contextmanager
def private_dir(parent: Path | None, prefix: str) -> Iterator[Path]:
    """A fresh directory (removed afterwards) for a CLI's home, under ``parent`` if given."""
    if parent is not None:
        parent.mkdir(parents=True, exist_ok=True)
    d = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def clip(text: str, n: int = 4000) -> str:
    text = text.strip()
    return text if len(text) <= n else text[: n - 20] + f" ... [{len(text) - n + 20} more]"
