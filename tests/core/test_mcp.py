"""The harness's tools over MCP, against a real robosuite scene and the viser interface: the
SDK's client lists the tools, calls them, gets pictures back; tool errors are MCP errors and
the rollout goes on. Streamable HTTP in this process (the test thread pumps the calls, as the
rollout thread does), stdio in a child process (as a CLI agent spawns it). Over HTTP only the
rollout's bearer token opens the endpoint: anything else is a 401, counted and logged."""

from __future__ import annotations

import asyncio
import base64
import concurrent.futures
import importlib.util
import json
import os
import re
import socket
import sys
import textwrap
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("mcp")
pytest.importorskip("uvicorn")

_MISSING = [m for m in ("robosuite", "viser", "playwright") if importlib.util.find_spec(m) is None]
#: the tests on a real world: robosuite, the viser interface and Debian's Chromium
world = pytest.mark.skipif(
    bool(_MISSING) or not Path("/usr/bin/chromium").exists(),
    reason=f"needs {', '.join(_MISSING) or 'Debian chromium (/usr/bin/chromium)'}; CI installs "
           "them (apt-get install -y chromium)")

BASELINE = Path(__file__).resolve().parents[2] / "harnesses" / "baseline"
SHOT = (320, 240)  # the screenshot size the tests ask of the harness


def session_for(controls: Any, root: Path = BASELINE) -> Any:
    from hevo.core import AgentSession
    from hevo.core.harness import LoadedHarness

    h = LoadedHarness(root)
    params = {**h.manifest.params, "screenshot_width": SHOT[0], "screenshot_height": SHOT[1]}
    box = h.module.build_tools(controls, params)
    session = AgentSession(toolbox=box, system_prompt=h.prompt,
                           instruction=controls.instruction, guide=dict(h.manifest.guide),
                           max_turns=200, time_limit_s=600, seed=0)
    # as the rollout runner does: controller events go on the timeline
    controls.listener = lambda kind, data: session._add(kind="feedback", name=kind, data=data)
    return session


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def http_target(url: str, token: str) -> Any:
    """A streamable-HTTP transport that sends ``token`` (built on the client's own loop)."""

    def make() -> Any:
        from mcp.client.streamable_http import create_mcp_http_client, streamable_http_client

        client = create_mcp_http_client(headers={"Authorization": f"Bearer {token}"})
        return streamable_http_client(url, http_client=client)

    return make


class Client:
    """The SDK's ``mcp.Client`` in one task on its own loop; ``call`` blocks while this thread
    pumps the bridge (the tools run here, on the thread that owns the simulator)."""

    def __init__(self, target: Any, pump: Any = None) -> None:
        self.pump = pump
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        self._queue: asyncio.Queue[Any] | None = None
        ready: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self._task = asyncio.run_coroutine_threadsafe(self._main(target, ready), self.loop)
        self._wait(ready, 120)

    async def _main(self, target: Any, ready: concurrent.futures.Future[Any]) -> None:
        import mcp

        self._queue = asyncio.Queue()
        if callable(target):
            target = target()
        try:
            async with mcp.Client(target) as client:
                ready.set_result(client)
                while (item := await self._queue.get()) is not None:
                    fn, fut = item
                    try:
                        fut.set_result(await fn(client))
                    except Exception as e:
                        fut.set_exception(e)
        except Exception as e:
            if not ready.done():
                ready.set_exception(e)
            raise

    def _wait(self, fut: concurrent.futures.Future[Any], timeout: float) -> Any:
        deadline = time.monotonic() + timeout
        while not fut.done():
            if self._task.done():
                self._task.result()  # raises what ended the client
            if time.monotonic() > deadline:
                raise TimeoutError("MCP call did not finish")
            if self.pump is not None:
                self.pump(0.005)
            else:
                time.sleep(0.005)
        return fut.result()

    def run(self, fn: Any, timeout: float = 120) -> Any:
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        assert self._queue is not None
        self.loop.call_soon_threadsafe(self._queue.put_nowait, (fn, fut))
        return self._wait(fut, timeout)

    def call(self, name: str, args: dict[str, Any] | None = None) -> Any:
        return self.run(lambda c: c.call_tool(name, args or {}))

    def list_tools(self) -> Any:
        return self.run(lambda c: c.list_tools())

    def close(self) -> None:
        if self._queue is not None and not self._task.done():
            self.loop.call_soon_threadsafe(self._queue.put_nowait, None)
            try:
                self._wait(self._task, 30)  # type: ignore[arg-type]
            except Exception:
                pass
        self.loop.call_soon_threadsafe(self.loop.stop)


def images(res: Any) -> list[bytes]:
    return [base64.b64decode(c.data) for c in res.content if getattr(c, "type", "") == "image"]


def text(res: Any) -> str:
    return "\n".join(c.text for c in res.content if getattr(c, "type", "") == "text")


# --------------------------------------------------------------------------- streamable HTTP


def test_http_calls_do_not_stall_on_nagle() -> None:
    """The bridge's listening socket must say TCP, or asyncio leaves Nagle on and each call
    waits ~40 ms for the client's delayed ACK. Checked on the accepted connections themselves
    (TCP_NODELAY), not by timing, so a loaded machine cannot fail it."""
    from hevo.core import AgentSession, Toolbox
    from hevo.core.mcp import ToolBridge

    box = Toolbox()

    @box.tool
    def ping() -> str:
        """Answers pong."""
        return "pong"

    session = AgentSession(toolbox=box, system_prompt="", instruction="", guide={},
                           max_turns=1000, time_limit_s=60, seed=0)
    bridge = ToolBridge(session)
    client = Client(http_target(bridge.serve_http(), bridge.token), pump=bridge.pump)
    try:
        for _ in range(3):
            assert client.call("ping").content[0].text == "pong"
        conns = list(bridge._server.server_state.connections)
        assert conns, "no open connection to inspect"
        for conn in conns:
            sock = conn.transport.get_extra_info("socket")
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY), "Nagle is on"
    finally:
        client.close()
        bridge.stop()


class SpecSession:
    """Exactly what the bridge may use of a session (the agent host's SessionProxy has the
    same three members): no toolbox, no timeline."""

    system_prompt = "Operate the fake arm."

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict[str, Any]]] = []

    def tool_specs(self) -> list[dict[str, Any]]:
        return [{"name": "echo", "description": "Echoes its text.",
                 "input_schema": {"type": "object", "properties": {"text": {"type": "string"}},
                                  "required": ["text"]}}]

    def call(self, name: str, arguments: dict[str, Any] | None = None) -> Any:
        from hevo.core import ToolResult

        self.calls.append((name, dict(arguments or {})))
        return ToolResult(text=f"{name}: {(arguments or {}).get('text')}")


def post(url: str, headers: dict[str, str]) -> int:
    """A raw JSON-RPC ``tools/list`` (what a foreign local process would send); the status."""
    body = json.dumps({"jsonrpc": "2.0", "id": 1, "method": "tools/list", "params": {}}).encode()
    req = urllib.request.Request(url, data=body, method="POST", headers={
        "content-type": "application/json", "accept": "application/json, text/event-stream",
        **headers})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return int(r.status)
    except urllib.error.HTTPError as e:
        return int(e.code)


def test_http_needs_the_rollout_s_bearer_token(caplog: pytest.LogCaptureFixture) -> None:
    from hevo.core.mcp import ToolBridge

    session = SpecSession()
    bridge = ToolBridge(session)  # type: ignore[arg-type]
    other = ToolBridge(SpecSession())  # type: ignore[arg-type]
    url = bridge.serve_http()
    assert bridge.token != other.token and len(bridge.token) >= 32
    try:
        with caplog.at_level("WARNING", logger="hevo.mcp"):
            assert post(url, {}) == 401
            assert post(url, {"Authorization": "Bearer " + other.token}) == 401
            assert post(url, {"Authorization": bridge.token}) == 401  # not a bearer header
            assert post(url, {"Authorization": "Bearer " + bridge.token + "x"}) == 401
        assert bridge.refused == 4
        assert [r["reason"] for r in bridge.refused_calls] == ["no token"] + ["wrong token"] * 3
        assert all(r["client"].startswith("127.0.0.1:") and r["path"] == "/mcp"
                   for r in bridge.refused_calls)
        assert sum("refused a request" in r.getMessage() for r in caplog.records) == 4
        assert bridge.token not in caplog.text
        # a wrong token with the SDK's own client: it cannot even initialise
        with pytest.raises(Exception):  # noqa: B017 - whatever the SDK raises for a 401
            Client(http_target(url, other.token), pump=bridge.pump).list_tools()
        assert bridge.refused > 4 and session.calls == []
        client = Client(http_target(url, bridge.token), pump=bridge.pump)
        try:
            tools = client.list_tools().tools
            assert [t.name for t in tools] == ["echo"]
            assert tools[0].input_schema["required"] == ["text"]
            res = client.call("echo", {"text": "hi"})
            assert text(res) == "echo: hi" and not res.is_error
        finally:
            client.close()
        assert session.calls == [("echo", {"text": "hi"})] and bridge.calls_served == 1
    finally:
        bridge.stop()


@pytest.fixture(scope="module")
def http_rollout() -> Any:
    from hevo.core import Case
    from hevo.core.mcp import ToolBridge
    from hevo.plugins.interfaces.viser import ViserInterface
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    iface = ViserInterface(ViserInterface.Config(
        width=640, height=360, points=20000,
        control={"cloud_width": 160, "cloud_height": 120}))
    sim = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=("lift",)))
    scene = sim.open(Case(task="lift", seed=0))
    controls = iface.open(scene)
    session = session_for(controls)
    bridge = ToolBridge(session)
    url = bridge.serve_http()
    client = Client(http_target(url, bridge.token), pump=bridge.pump)
    yield session, bridge, client, scene
    client.close()
    bridge.stop()
    controls.close()
    iface.close()
    sim.close()


@pytest.mark.slow
@world
def test_lists_the_harness_tools_with_schemas_from_signatures(http_rollout: Any) -> None:
    session, _, client, _ = http_rollout
    tools = {t.name: t for t in client.list_tools().tools}
    assert list(tools) == [t["name"] for t in session.tool_specs()]
    mv = tools["move_target"]
    assert set(mv.input_schema["properties"]) == {"dx", "dy", "dz"}
    assert mv.input_schema["properties"]["dx"]["type"] == "number"
    assert "world frame" in mv.description  # the docstring is the description
    assert tools["locate"].input_schema["required"] == ["object"]


@pytest.mark.slow
@world
def test_calls_run_on_the_real_simulator_and_return_images(http_rollout: Any) -> None:
    session, bridge, client, scene = http_rollout
    res = client.call("screenshot")
    assert not res.is_error, text(res)
    pics = images(res)
    assert len(pics) == 1 and png_size(pics[0]) == SHOT
    assert text(res).startswith("screenshot (oblique view)")  # the default view comes first
    res = client.call("screenshot", {"view": "top"})
    assert png_size(images(res)[0]) == SHOT
    res = client.call("locate", {"object": "cube"})
    assert not res.is_error
    m = re.search(r"centre \(([-0-9.]+), ([-0-9.]+), ([-0-9.]+)\)", text(res))
    assert m, text(res)
    center = [float(v) for v in m.groups()]
    truth = scene.object_position("cube")
    assert sum((a - b) ** 2 for a, b in zip(center, truth, strict=True)) ** 0.5 < 0.03
    before = scene.eef_pose().pos
    client.call("move_target", {"dz": -0.04})
    res = client.call("execute")
    assert not res.is_error, text(res)
    steps = re.search(r"in (\d+) steps", text(res))
    assert steps and int(steps.group(1)) > 0, text(res)
    assert scene.eef_pose().pos[2] < before[2] - 0.02  # the real arm moved
    kinds = [e.name for e in session.timeline if e.kind == "feedback"]
    assert "execute" in kinds and "target" in kinds  # controller feedback on the timeline
    assert bridge.calls_served >= 5


@pytest.mark.slow
@world
def test_tool_errors_are_mcp_errors_and_the_rollout_goes_on(http_rollout: Any) -> None:
    session, _, client, _ = http_rollout
    n = session.tool_calls
    bad = client.call("screenshot", {"view": "nowhere"})
    assert bad.is_error and "unknown view" in text(bad)
    bad = client.call("move_target", {"dx": "far"})
    assert bad.is_error and "invalid arguments" in text(bad)
    bad = client.call("no_such_tool")
    assert bad.is_error and "unknown tool" in text(bad)
    ok = client.call("get_state")
    assert not ok.is_error and "robot gripper" in text(ok)
    assert session.tool_calls == n + 4 and not session.done
    errors = [e for e in session.timeline[-4:] if e.is_error]
    assert len(errors) == 3


# --------------------------------------------------------------------------- stdio

SERVER = textwrap.dedent('''
    """A rollout process serving the baseline harness over stdio (what a CLI agent spawns)."""
    from pathlib import Path

    from hevo.core import Case
    from hevo.core.mcp import ToolBridge
    from hevo.plugins.interfaces.viser import ViserInterface
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    from hevo.core import AgentSession
    from hevo.core.harness import LoadedHarness


    def session_for(controls):
        h = LoadedHarness(Path({baseline!r}))
        params = {{**h.manifest.params, "screenshot_width": {w}, "screenshot_height": {h}}}
        box = h.module.build_tools(controls, params)
        return AgentSession(toolbox=box, system_prompt=h.prompt,
                            instruction=controls.instruction, guide=dict(h.manifest.guide),
                            max_turns=200, time_limit_s=600, seed=0)


    iface = ViserInterface(ViserInterface.Config(
        width=320, height=240, points=10000,
        control={{"cloud_width": 160, "cloud_height": 120}}))
    sim = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=("lift",)))
    scene = sim.open(Case(task="lift", seed=1))
    controls = iface.open(scene)
    session = session_for(controls)

    @session.toolbox.tool
    def shout() -> str:
        """Prints to stdout, as a careless harness tool might."""
        print("stray output on stdout")
        return "shouted"

    try:
        ToolBridge(session).serve_stdio()
    finally:
        controls.close()
        iface.close()
        sim.close()
''')


@pytest.mark.slow
@world
def test_stdio_server_in_a_child_process(tmp_path: Path) -> None:
    from mcp import StdioServerParameters

    script = tmp_path / "serve.py"
    script.write_text(SERVER.format(baseline=str(BASELINE), w=SHOT[0], h=SHOT[1]))
    params = StdioServerParameters(command=sys.executable, args=[str(script)],
                                   env={**os.environ, "PYTHONUNBUFFERED": "1"})
    client = Client(params)
    try:
        names = [t.name for t in client.list_tools().tools]
        assert "screenshot" in names and "execute" in names and "shout" in names
        res = client.call("screenshot", {"view": "front"})
        assert not res.is_error, text(res)
        assert png_size(images(res)[0]) == SHOT
        assert client.call("shout").content[0].text == "shouted"  # stdout stayed clean
        bad = client.call("locate", {"object": "unicorn"})
        assert bad.is_error and "unknown object" in text(bad)
        res = client.call("get_state")
        assert not res.is_error and "executes used: 0" in text(res)
    finally:
        client.close()
