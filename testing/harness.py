"""A harness's tools, for the harness's own tests, built in a process of their own.

A harness's protected tests judge code the optimizer wrote. Imported into the test's process,
that code could rewrite pytest (patch ``runtest``, print a summary and exit 0) and pass every
test, however broken the commit. So the gate's test process never sees the harness's code:
the tests read the commit's files (``harness.yaml``, the prompt, the tests folder), and reach
the tools only through :func:`harness_tools`, which builds them in a harness host (the process
rollouts use, ``python -m hevo.core.harness_host --serve-tests``) and calls them over a channel.
The test's own :class:`~hevo.core.Controls` (a toy world) answers the tools' requests from the
test's process, and every result is validated as a rollout's is::

    from hevo.testing.harness import harness_tools

    def test_move_is_clipped():
        c = ToyControls()
        box = harness_tools(ROOT, c)          # build_tools(c, the manifest's params)
        res = box.get("move_target").call({"dx": 1.0})
        assert res.data["clipped"]

In the gate the host is the gate's own (sandboxed, on the commit's whole tree; ``root`` only
names the harness); elsewhere (a harness author running ``pytest``, hevo's own tests) the first
call starts one on ``root`` as a plain subprocess, kept for the rest of the session. One build
is live at a time: a new :func:`harness_tools` closes the one before.
"""

from __future__ import annotations

import atexit
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hevo.core.contracts import Controls
from hevo.core.ipc import Channel
from hevo.core.rollout import HarnessBuildFailed, HarnessClient, HarnessGone
from hevo.core.tools import ToolResult

#: the environment variable that hands a test process the gate's harness host (a descriptor)
ENV_FD = "HEVO_HARNESS_FD"
DEFAULT_TIMEOUT_S = 60.0


class BuildFailed(Exception):
    """``build_tools`` raised (or the tools module did not import); the message is the
    harness's own error and traceback."""


class HostGone(RuntimeError):
    """The harness host broke the protocol, died or did not answer in time."""


@dataclass(frozen=True)
class ToolSpec:
    name: str
    description: str
    input_schema: dict[str, Any]


class _Host:
    """One channel to one harness host, and the build that is live on it."""

    def __init__(self, channel: Channel, proc: subprocess.Popen[bytes] | None = None) -> None:
        self.channel = channel
        self.proc = proc
        self.live: HarnessTools | None = None
        self.broken: str | None = None

    def close(self) -> None:
        self.channel.close()
        if self.proc is not None:
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


_hosts: dict[str, _Host] = {}
_lock = threading.Lock()


def _host(root: Path) -> _Host:
    fd = os.environ.get(ENV_FD)
    key = "gate" if fd else str(root.resolve())
    with _lock:
        h = _hosts.get(key)
        if h is None:
            if fd:
                if not fd.isdigit():
                    raise HostGone(f"{ENV_FD}={fd!r} is not a file descriptor")
                h = _Host(Channel.from_fd(int(fd)))
            else:
                h = _spawn(root)
            _hosts[key] = h
        return h


def _spawn(root: Path) -> _Host:
    if not (root / "harness.yaml").is_file():
        raise FileNotFoundError(f"{root} holds no harness.yaml: give harness_tools the "
                                "harness's root folder")
    mine, theirs = socket.socketpair()
    try:
        # -P: the harness's folder is on sys.path only once the tools module is loaded, so
        # nothing in it can shadow hevo or its dependencies (as in the gate and in rollouts)
        proc = subprocess.Popen(
            [sys.executable, "-P", "-m", "hevo.core.harness_host", "--serve-tests",
             str(theirs.fileno()), str(root.resolve())],
            pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, cwd=str(root))
    finally:
        theirs.close()
    return _Host(Channel(mine), proc)


@atexit.register
def shutdown() -> None:
    """End every harness host this process started (also at exit)."""
    with _lock:
        for h in _hosts.values():
            try:
                h.close()
            except Exception:
                pass
        _hosts.clear()


class _Tool:
    def __init__(self, owner: HarnessTools, spec: ToolSpec) -> None:
        self._owner = owner
        self.spec = spec
        self.name, self.description, self.input_schema = (spec.name, spec.description,
                                                          spec.input_schema)

    def call(self, arguments: dict[str, Any] | None = None) -> ToolResult:
        return self._owner.call(self.name, arguments or {})


class HarnessTools:
    """The tools of one build: ``names()``, ``get(name).call(arguments)``, iteration over
    their specs (``name``, ``description``, ``input_schema``), like a
    :class:`~hevo.core.Toolbox`; a call's result is validated as in a rollout (text, images
    and data bounded)."""

    def __init__(self, host: _Host, client: HarnessClient, specs: list[ToolSpec],
                 timeout_s: float) -> None:
        self._host = host
        self._client = client
        self._timeout_s = timeout_s
        self._tools = {s.name: _Tool(self, s) for s in specs}
        self.closed = False

    def names(self) -> list[str]:
        return list(self._tools)

    def __iter__(self) -> Iterator[_Tool]:
        return iter(list(self._tools.values()))

    def __contains__(self, name: object) -> bool:
        return name in self._tools

    def __len__(self) -> int:
        return len(self._tools)

    def get(self, name: str) -> _Tool | None:
        return self._tools.get(name)

    def call(self, name: str, arguments: dict[str, Any] | None = None) -> ToolResult:
        if self.closed:
            raise RuntimeError("this build is closed (a later harness_tools() replaced it)")
        if self._host.broken:
            raise HostGone(self._host.broken)
        try:
            return self._client.call(name, dict(arguments or {}),
                                     time.monotonic() + self._timeout_s)
        except HarnessGone as e:
            self._host.broken = f"the harness host is gone: {e}"
            raise HostGone(self._host.broken) from None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self._host.live is self:
            self._host.live = None
        if not self._host.broken:
            try:
                self._host.channel.send({"op": "close"})
            except Exception as e:
                self._host.broken = f"the harness host is gone: {e}"

    def __enter__(self) -> HarnessTools:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def harness_tools(root: str | os.PathLike[str], controls: Controls,
                  params: dict[str, Any] | None = None, *, instruction: str | None = None,
                  timeout_s: float = DEFAULT_TIMEOUT_S) -> HarnessTools:
    """The tools of the harness at ``root``, built by ``build_tools(controls, params)`` in the
    harness host (``params``: the manifest's when None). ``instruction`` is what the tools see
    as ``controls.instruction`` (default: the test's ``controls.instruction``). Raises
    :class:`BuildFailed` when the build raises, :class:`HostGone` when the host does not answer
    within ``timeout_s`` or breaks the protocol."""
    host = _host(Path(root))
    if host.broken:
        raise HostGone(host.broken)
    if host.live is not None:
        host.live.close()
    client = HarnessClient(host.channel, controls)
    text = instruction if instruction is not None else str(getattr(controls, "instruction", ""))
    try:
        raw = client.open(text, time.monotonic() + timeout_s,
                          None if params is None else dict(params))
    except HarnessBuildFailed as e:
        raise BuildFailed(str(e)) from None
    except HarnessGone as e:
        host.broken = f"the harness host is gone: {e}"
        raise HostGone(host.broken) from None
    specs = [ToolSpec(t["name"], t["description"], t["input_schema"]) for t in raw]
    box = HarnessTools(host, client, specs, timeout_s)
    host.live = box
    return box
