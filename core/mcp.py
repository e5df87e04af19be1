"""The harness's tools over MCP: the same definitions the scripted agent calls over its channel.

The bridge serves any session-like object with exactly ``tool_specs()`` (a list of ``{name,
description, input_schema}``), ``call(name, args) -> ToolResult`` and ``system_prompt``: the
agent host's ``SessionProxy`` or an in-process ``AgentSession``. The MCP server's event loop runs
on a background thread and hands each ``tools/call`` to the thread that calls
:meth:`ToolBridge.pump`. Pictures become MCP image content; a tool error is an MCP error result
and the rollout goes on.

Over streamable HTTP the endpoint takes only requests that carry the rollout's own random bearer
token (``Authorization: Bearer <ToolBridge.token>``), which only the rollout's agent CLI receives
(in its environment or a private file, never on a command line). Any other request gets HTTP 401
and is logged and counted (:attr:`ToolBridge.refused`, :attr:`ToolBridge.refused_calls`), so a
local process that finds the port can neither list nor call the tools.
"""

from __future__ import annotations

import asyncio
import base64
import hmac
import logging
import queue
import secrets
import socket
import threading
from concurrent.futures import Future
from typing import Any, Protocol

from .tools import ToolResult

log = logging.getLogger("hevo.mcp")

#: refused requests kept in detail (all are counted)
REFUSED_KEPT = 50


class ToolSession(Protocol):
    """What the bridge uses of a session."""

    system_prompt: str

    def tool_specs(self) -> list[dict[str, Any]]: ...

    def call(self, name: str, arguments: dict[str, Any] | None = None) -> ToolResult: ...

MIME = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg", "webp": "image/webp"}


def to_mcp_result(res: ToolResult) -> Any:
    import mcp_types as types

    content: list[Any] = [types.TextContent(text=res.text)]
    for im in res.images:
        content.append(types.ImageContent(data=base64.b64encode(im.data).decode(),
                                          mime_type=MIME.get(im.format, "image/png")))
    # no structured_content: both CLIs then show the model only the JSON of the data and the
    # harness's feedback text never reaches it; the data stays on the rollout's timeline
    return types.CallToolResult(content=content, is_error=res.is_error)


def mcp_tools(session: ToolSession) -> list[Any]:
    import mcp_types as types

    return [types.Tool(name=str(t["name"]), description=str(t.get("description") or ""),
                       input_schema=dict(t.get("input_schema") or {"type": "object"}))
            for t in session.tool_specs()]


class _BearerGate:
    """ASGI middleware: an HTTP request without ``Authorization: Bearer <token>`` gets 401."""

    def __init__(self, app: Any, token: str, bridge: ToolBridge) -> None:
        self.app = app
        self.expected = f"Bearer {token}".encode()
        self.bridge = bridge

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope.get("type") == "http":
            auth = [v for k, v in scope.get("headers") or () if k.lower() == b"authorization"]
            if len(auth) != 1 or not hmac.compare_digest(auth[0], self.expected):
                self.bridge._refuse(scope, "no token" if not auth else "wrong token")
                body = b"unauthorized: this MCP endpoint belongs to another rollout\n"
                await send({"type": "http.response.start", "status": 401, "headers": [
                    (b"content-type", b"text/plain"), (b"content-length", str(len(body)).encode()),
                    (b"www-authenticate", b'Bearer realm="hevo"')]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


class ToolBridge:
    """Serve ``session``'s tools; execute calls on the thread that pumps."""

    def __init__(self, session: ToolSession, name: str = "hevo") -> None:
        self.session = session
        self.name = name
        self._calls: queue.Queue[tuple[str, dict[str, Any], Future[ToolResult]]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self.url: str | None = None
        #: the bearer token a client must send (fresh per bridge, i.e. per rollout)
        self.token = secrets.token_urlsafe(32)
        self.calls_served = 0
        #: requests refused for a missing or wrong token, and the first REFUSED_KEPT of them
        self.refused = 0
        self.refused_calls: list[dict[str, Any]] = []
        self._refused_lock = threading.Lock()

    def _refuse(self, scope: Any, reason: str) -> None:
        client = scope.get("client")
        entry = {"reason": reason, "method": scope.get("method"), "path": scope.get("path"),
                 "client": f"{client[0]}:{client[1]}" if client else None}
        with self._refused_lock:
            self.refused += 1
            if len(self.refused_calls) < REFUSED_KEPT:
                self.refused_calls.append(entry)
        log.warning("MCP endpoint %s refused a request (%s) from %s", self.url, reason,
                    entry["client"])

    def _mcp_server(self, inline: bool) -> Any:
        import mcp_types as types
        from mcp.server.lowlevel import Server

        async def list_tools(ctx: Any, params: Any) -> Any:
            return types.ListToolsResult(tools=mcp_tools(self.session))

        async def call_tool(ctx: Any, params: Any) -> Any:
            args = dict(params.arguments or {})
            if inline:
                res = self.session.call(params.name, args)
            else:
                fut: Future[ToolResult] = Future()
                self._calls.put((params.name, args, fut))
                res = await asyncio.wrap_future(fut)
            self.calls_served += 1
            return to_mcp_result(res)

        return Server(self.name, version="0.1.0", on_list_tools=list_tools,
                      on_call_tool=call_tool,
                      instructions=self.session.system_prompt[:4000] or None)

    # ------------------------------------------------------------------ streamable HTTP
    def serve_http(self, host: str = "127.0.0.1") -> str:
        """Start serving on a free loopback port; returns the endpoint URL (``.../mcp``). Clients
        must send :attr:`token` as a bearer token."""
        import uvicorn

        app = _BearerGate(self._mcp_server(inline=False).streamable_http_app(host=host),
                          self.token, self)
        # IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY only on sockets whose proto says TCP,
        # and accepted connections inherit it; without it every call waits ~40 ms (Nagle
        # against the client's delayed ACK)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, 0))
        port = sock.getsockname()[1]
        config = uvicorn.Config(app, log_level="warning", lifespan="on")
        server = uvicorn.Server(config)
        self._server = server
        started = threading.Event()

        def run() -> None:
            async def main() -> None:
                task = asyncio.create_task(server.serve(sockets=[sock]))
                while not server.started and not task.done():
                    await asyncio.sleep(0.01)
                started.set()
                await task

            asyncio.run(main())

        self._thread = threading.Thread(target=run, name="hevo-mcp", daemon=True)
        self._thread.start()
        if not started.wait(15):
            raise RuntimeError("the MCP server did not start within 15 s")
        self.url = f"http://{host}:{port}/mcp"
        return self.url

    def pump(self, timeout: float = 0.1) -> bool:
        """Execute at most one pending tool call on this thread. True if one ran."""
        try:
            name, args, fut = self._calls.get(timeout=timeout)
        except queue.Empty:
            return False
        try:
            fut.set_result(self.session.call(name, args))
        except BaseException as e:  # the session already turns tool errors into results
            fut.set_exception(e)
        return True

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(5)
        # fail calls still waiting, so no client hangs on a dead rollout
        while True:
            try:
                _, _, fut = self._calls.get_nowait()
            except queue.Empty:
                break
            fut.set_result(ToolResult(text="the rollout has ended", is_error=True, done=True))

    # ------------------------------------------------------------------ stdio
    def serve_stdio(self) -> None:
        """Serve over this process's stdin/stdout until the client closes (calls run inline)."""
        from mcp.server.stdio import stdio_server

        server = self._mcp_server(inline=True)

        async def main() -> None:
            async with stdio_server() as (read, write):
                await server.run(read, write, server.create_initialization_options())

        asyncio.run(main())
