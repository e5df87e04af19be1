"""Local model servers that speak the real wire protocols and replay scripted model turns.

They let the real agent CLIs run end to end with no model API: point Codex at
:class:`ResponsesServer` (the OpenAI Responses API, ``POST {base_url}/responses``, streamed),
Claude Code at :class:`MessagesServer` (the Anthropic Messages API, ``POST /v1/messages``,
streamed) and any chat-completions client at :class:`ChatServer`
(``POST {base_url}/chat/completions``). Each serves on ``127.0.0.1`` with the standard library
only, and replays a *script*: a list of steps, or a callable that picks the step for each request
(a "policy" that reads the tool results the client sent back, as a model would).

A step is a :class:`Turn` (text, reasoning, tool calls, token usage), a :class:`Stall` (the
server accepts the request and never answers) or a :class:`Fail` (an HTTP error such as 429 or
500). A :class:`Call` names a tool the way the harness or the CLI names it (``locate``,
``apply_patch``, ``Edit``, ``exec_command``); the server finds it among the tools the client
offered in that request (a Codex MCP namespace, Claude Code's ``mcp__hevo__locate``, a Codex
code-mode ``exec`` script) and sends the call in the form that client expects. A call the server
cannot express is listed in ``problems``, so a test can assert there were none.

:func:`loopback_only` runs a block with the calling thread in a fresh network namespace that has
only loopback (root, Linux), so CLIs started in it cannot reach anything but these servers.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import os
import re
import socket
import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

__all__ = [
    "Call",
    "ChatServer",
    "Exchange",
    "Fail",
    "LiftPolicy",
    "MessagesServer",
    "ResponsesServer",
    "ScriptedServer",
    "Stall",
    "Tokens",
    "ToolOutput",
    "Turn",
    "llm_plugin_env",
    "loopback_only",
    "run_with",
]


# --------------------------------------------------------------------------- script steps


@dataclass(frozen=True)
class Tokens:
    """Token usage a turn reports. ``None`` estimates from the request (about 4 bytes a token;
    the previous request's input counts as cached, as a prompt cache would)."""

    input: int | None = None
    cached: int | None = None
    output: int | None = None
    reasoning: int = 0


@dataclass(frozen=True)
class Call:
    """A tool call: ``arguments`` is a JSON object, or text for a freeform tool (``apply_patch``)."""

    name: str
    arguments: dict[str, Any] | str = field(default_factory=dict)


@dataclass(frozen=True)
class Turn:
    """One model response: optional reasoning, a message, and tool calls (in order)."""

    text: str = ""
    calls: Sequence[Call] = ()
    reasoning: str = ""
    tokens: Tokens = Tokens()
    delay_s: float = 0.0


@dataclass(frozen=True)
class Stall:
    """Accept the request and never answer: for ``seconds`` (None: until the server stops). With
    ``after_headers`` the server first sends the response headers and the stream's first event."""

    seconds: float | None = None
    after_headers: bool = False


@dataclass(frozen=True)
class Fail:
    """Answer with an HTTP error in the protocol's error format (429 carries ``Retry-After``)."""

    status: int = 500
    message: str = "the scripted server failed on purpose"
    retry_after: float | None = None


Step = Turn | Stall | Fail


@dataclass(frozen=True)
class ToolOutput:
    """A tool result the client sent back to the model."""

    call_id: str
    name: str
    text: str
    images: int = 0
    is_error: bool = False


@dataclass
class Exchange:
    """One request the server received, as the script sees it."""

    index: int
    path: str
    headers: dict[str, str]
    body: dict[str, Any]
    tools: list[str]
    outputs: list[ToolOutput]
    images: int
    t: float
    step: Step | None = None

    @property
    def last_output(self) -> str:
        """Text of the newest tool result in the request ('' when there is none)."""
        return self.outputs[-1].text if self.outputs else ""

    @property
    def model(self) -> str:
        return str(self.body.get("model", ""))


Script = Sequence[Step | Callable[[Exchange], Step]] | Callable[[Exchange], Step]


def _ids() -> Iterator[int]:
    n = 0
    while True:
        n += 1
        yield n


# --------------------------------------------------------------------------- server base


class ScriptedServer:
    """Base of the protocol servers: a threaded stdlib HTTP server on a free loopback port.

    Use as a context manager (or :meth:`start` / :meth:`stop`). ``requests`` holds every request
    that consumed a step, ``side_requests`` the client's housekeeping requests (answered without
    consuming the script), ``problems`` the calls the server could not express.
    """

    protocol = ""

    def __init__(self, script: Script, *, then: Step | None = None,
                 host: str = "127.0.0.1") -> None:
        self._script = script
        self._then = then if then is not None else Turn(text="(the scripted model has no more "
                                                              "turns)")
        self.host = host
        self.requests: list[Exchange] = []
        self.side_requests: list[Exchange] = []
        self.problems: list[str] = []
        self.exhausted = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._ids = _ids()
        self._prev_input = 0
        self.t0 = time.monotonic()

    # ---- lifecycle
    def start(self) -> ScriptedServer:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            disable_nagle_algorithm = True

            def log_message(self, format: str, *args: Any) -> None:
                pass

            def do_POST(self) -> None:
                server._handle(self, "POST")

            def do_GET(self) -> None:
                server._handle(self, "GET")

        self._httpd = ThreadingHTTPServer((self.host, 0), Handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={
            "poll_interval": 0.05}, name=f"hevo-{self.protocol}-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None

    def __enter__(self) -> ScriptedServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def port(self) -> int:
        assert self._httpd is not None, "start the server first"
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def base_url(self) -> str:
        """What the client is configured with."""
        return self.url

    # ---- protocol hooks
    def kind_of(self, method: str, path: str, body: dict[str, Any]) -> str | None:
        """'agent' (consumes a step), 'side' (housekeeping), or None (404)."""
        raise NotImplementedError

    def inventory(self, body: dict[str, Any]) -> list[str]:
        raise NotImplementedError

    def tool_outputs(self, body: dict[str, Any]) -> list[ToolOutput]:
        raise NotImplementedError

    def count_images(self, body: dict[str, Any]) -> int:
        return _count_images(body)

    def send_turn(self, h: BaseHTTPRequestHandler, ex: Exchange, turn: Turn,
                  usage: dict[str, int]) -> None:
        raise NotImplementedError

    def send_side(self, h: BaseHTTPRequestHandler, ex: Exchange) -> None:
        _send_json(h, 404, {"error": "not found"})

    def error_body(self, fail: Fail) -> dict[str, Any]:
        return {"error": {"message": fail.message, "type": "server_error", "code": fail.status}}

    def first_event(self) -> bytes:
        return b""

    # ---- request handling
    def _handle(self, h: BaseHTTPRequestHandler, method: str) -> None:
        length = int(h.headers.get("content-length") or 0)
        raw = h.rfile.read(length) if length else b""
        try:
            body = json.loads(raw) if raw else {}
        except ValueError:
            body = {}
        path = h.path
        kind = self.kind_of(method, path.split("?", 1)[0], body)
        if kind is None:
            _send_json(h, 404, {"error": {"message": f"no route {method} {path}"}})
            return
        ex = Exchange(index=0, path=path, headers={k.lower(): v for k, v in h.headers.items()},
                      body=body, tools=self.inventory(body) if kind == "agent" else [],
                      outputs=self.tool_outputs(body) if kind == "agent" else [],
                      images=self.count_images(body), t=round(time.monotonic() - self.t0, 4))
        if kind == "side":
            with self._lock:
                self.side_requests.append(ex)
            self.send_side(h, ex)
            return
        with self._lock:
            ex.index = len(self.requests)
            self.requests.append(ex)
            step = self._step(ex)
            ex.step = step
            est_in = max(1, len(raw) // 4)
            prev, self._prev_input = self._prev_input, est_in
        if isinstance(step, Fail):
            headers = {}
            if step.retry_after is not None:
                headers["retry-after"] = f"{step.retry_after:g}"
            _send_json(h, step.status, self.error_body(step), headers)
            return
        if isinstance(step, Stall):
            self._stall(h, step)
            return
        if step.delay_s:
            self._stop.wait(step.delay_s)
        tk = step.tokens
        out_est = (len(step.text) + len(step.reasoning)
                   + sum(len(json.dumps(c.arguments)) for c in step.calls)) // 4 + 8
        usage = {
            "input": tk.input if tk.input is not None else est_in,
            "cached": tk.cached if tk.cached is not None else min(prev, est_in),
            "output": tk.output if tk.output is not None else out_est,
            "reasoning": tk.reasoning,
        }
        usage["cached"] = min(usage["cached"], usage["input"])
        try:
            self.send_turn(h, ex, step, usage)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def _step(self, ex: Exchange) -> Step:
        s = self._script
        if callable(s):
            step = s(ex)
        else:
            i = ex.index
            if i < len(s):
                item = s[i]
                step = item(ex) if callable(item) else item
            else:
                self.exhausted = True
                step = self._then
        if not isinstance(step, Turn | Stall | Fail):
            raise TypeError(f"a script step must be a Turn, Stall or Fail, not {step!r}")
        return step

    def _stall(self, h: BaseHTTPRequestHandler, step: Stall) -> None:
        try:
            if step.after_headers:
                h.send_response(200)
                h.send_header("content-type", "text/event-stream")
                h.send_header("connection", "close")
                h.end_headers()
                h.wfile.write(self.first_event())
                h.wfile.flush()
            self._stop.wait(step.seconds)
        except (BrokenPipeError, ConnectionResetError):
            pass
        h.close_connection = True

    def note_problem(self, text: str) -> None:
        with self._lock:
            self.problems.append(text)

    def new_id(self, prefix: str) -> str:
        return f"{prefix}_{next(self._ids):04d}{uuid.uuid4().hex[:8]}"


def _send_json(h: BaseHTTPRequestHandler, status: int, obj: Any,
               headers: dict[str, str] | None = None) -> None:
    data = json.dumps(obj).encode()
    h.send_response(status)
    h.send_header("content-type", "application/json")
    h.send_header("content-length", str(len(data)))
    for k, v in (headers or {}).items():
        h.send_header(k, v)
    h.end_headers()
    h.wfile.write(data)


def _send_sse(h: BaseHTTPRequestHandler, events: list[tuple[str, dict[str, Any]]]) -> None:
    data = b"".join(f"event: {name}\ndata: {json.dumps(payload)}\n\n".encode()
                    for name, payload in events)
    h.send_response(200)
    h.send_header("content-type", "text/event-stream")
    h.send_header("cache-control", "no-cache")
    h.send_header("content-length", str(len(data)))
    h.end_headers()
    h.wfile.write(data)


def _count_images(obj: Any) -> int:
    if isinstance(obj, dict):
        t = obj.get("type")
        own = 1 if t in ("input_image", "image", "image_url") else 0
        return own + sum(_count_images(v) for v in obj.values())
    if isinstance(obj, list):
        return sum(_count_images(v) for v in obj)
    return 0


def _text_of(content: Any) -> tuple[str, int]:
    """Text and image count of a tool result's content (a string or a list of parts)."""
    if isinstance(content, str):
        return content, 0
    texts: list[str] = []
    images = 0
    for part in content or []:
        if isinstance(part, dict):
            t = part.get("type")
            if t in ("input_image", "image", "image_url"):
                images += 1
            elif isinstance(part.get("text"), str):
                texts.append(part["text"])
            elif t == "tool_result":
                sub, n = _text_of(part.get("content"))
                texts.append(sub)
                images += n
    return "\n".join(texts), images


# --------------------------------------------------------------------------- OpenAI Responses


class ResponsesServer(ScriptedServer):
    """The OpenAI Responses API as Codex uses it: ``POST {base_url}/responses``, streamed events
    (``response.created``, ``response.output_item.added`` / ``.done``, ``response.completed`` with
    usage). Tool calls go out as ``function_call`` items (with the MCP ``namespace`` Codex
    declares), ``custom_tool_call`` for freeform tools, or, for models Codex runs in code mode, as
    one ``exec`` script that calls the tools in order and returns their text and images."""

    protocol = "responses"

    @property
    def base_url(self) -> str:
        return self.url + "/v1"

    def kind_of(self, method: str, path: str, body: dict[str, Any]) -> str | None:
        if method == "POST" and path.endswith("/responses"):
            return "agent"
        if method == "GET" and path.endswith("/models"):
            return "side"
        return None

    def send_side(self, h: BaseHTTPRequestHandler, ex: Exchange) -> None:
        _send_json(h, 200, {"object": "list", "data": []})

    # which tools the request offers: name -> (kind, namespace)
    def _catalog(self, body: dict[str, Any]) -> dict[str, Any]:
        direct: dict[str, tuple[str, str | None]] = {}
        code_exec: tuple[str, str | None] | None = None
        nested: set[str] = set()
        deferred: list[str] = []

        def walk(tools: list[Any], ns: str | None) -> None:
            nonlocal code_exec
            for t in tools or []:
                if not isinstance(t, dict):
                    continue
                typ, name = t.get("type"), t.get("name")
                if typ == "namespace":
                    walk(t.get("tools", []), name)
                elif typ in ("function", "custom") and name:
                    if typ == "custom" and name == "exec" and "V8" in (t.get("description") or ""):
                        code_exec = (name, ns)
                        desc = t.get("description") or ""
                        nested.update(re.findall(r"^### `([A-Za-z0-9_]+)`", desc, re.M))
                    else:
                        direct[name] = (typ, ns)

        walk(body.get("tools", []), None)
        for item in body.get("input", []):
            if isinstance(item, dict) and item.get("type") == "additional_tools":
                walk(item.get("tools", []), None)
            if isinstance(item, dict) and item.get("type") == "message":
                for c in item.get("content", []) or []:
                    text = c.get("text", "") if isinstance(c, dict) else ""
                    if "Deferred tool namespaces" in text:
                        deferred += re.findall(r"^- (mcp__[A-Za-z0-9_-]+):", text, re.M)
        return {"direct": direct, "exec": code_exec, "nested": nested, "deferred": deferred}

    def inventory(self, body: dict[str, Any]) -> list[str]:
        cat = self._catalog(body)
        names = [f"{ns}.{n}" if ns else n for n, (_, ns) in cat["direct"].items()]
        if cat["exec"]:
            names += [f"exec:{n}" for n in sorted(cat["nested"])]
            names += [f"exec:{ns}.*" for ns in cat["deferred"]]
        return names

    def tool_outputs(self, body: dict[str, Any]) -> list[ToolOutput]:
        names: dict[str, str] = {}
        out: list[ToolOutput] = []
        for item in body.get("input", []):
            if not isinstance(item, dict):
                continue
            typ = item.get("type")
            if typ in ("function_call", "custom_tool_call"):
                names[item.get("call_id", "")] = item.get("name", "")
            elif typ in ("function_call_output", "custom_tool_call_output"):
                text, images = _text_of(item.get("output"))
                cid = item.get("call_id", "")
                out.append(ToolOutput(call_id=cid, name=names.get(cid, ""), text=text,
                                      images=images))
        return out

    def first_event(self) -> bytes:
        ev = {"type": "response.created", "response": {"id": self.new_id("resp"),
                                                        "object": "response",
                                                        "status": "in_progress", "output": []}}
        return f"event: response.created\ndata: {json.dumps(ev)}\n\n".encode()

    def _js_call(self, call: Call, cat: dict[str, Any]) -> str | None:
        """A JavaScript statement for Codex's code-mode ``exec`` that calls ``call``."""
        name = call.name
        if name in cat["nested"]:
            fn = name
        elif cat["deferred"]:
            fn = f"{cat['deferred'][0]}__{name}"
        else:
            return None
        fn = re.sub(r"[^A-Za-z0-9_$]", "_", fn)
        arg = json.dumps(call.arguments)
        return (f"{{ const r = await tools.{fn}({arg});\n"
                "  if (r && typeof r === 'object' && Array.isArray(r.content)) {\n"
                "    for (const c of r.content) {\n"
                "      if (c.type === 'image') image(c); else if (c.type === 'text') text(c.text);\n"
                "    }\n"
                "    if (r.isError) text('(tool error)');\n"
                "  } else { text(r); } }")

    def send_turn(self, h: BaseHTTPRequestHandler, ex: Exchange, turn: Turn,
                  usage: dict[str, int]) -> None:
        cat = self._catalog(ex.body)
        items: list[dict[str, Any]] = []
        if turn.reasoning:
            items.append({"type": "reasoning", "id": self.new_id("rs"),
                          "summary": [{"type": "summary_text", "text": turn.reasoning}]})
        if turn.text:
            items.append({"type": "message", "id": self.new_id("msg"), "role": "assistant",
                          "status": "completed",
                          "content": [{"type": "output_text", "text": turn.text,
                                       "annotations": []}]})
        script: list[str] = []
        for call in turn.calls:
            direct = cat["direct"].get(call.name)
            cid = self.new_id("call")
            if direct is not None:
                typ, ns = direct
                if typ == "custom":
                    item: dict[str, Any] = {"type": "custom_tool_call", "id": self.new_id("ctc"),
                                            "call_id": cid, "name": call.name,
                                            "input": call.arguments if isinstance(
                                                call.arguments, str) else json.dumps(
                                                call.arguments)}
                else:
                    item = {"type": "function_call", "id": self.new_id("fc"), "call_id": cid,
                            "name": call.name, "arguments": call.arguments if isinstance(
                                call.arguments, str) else json.dumps(call.arguments)}
                if ns:
                    item["namespace"] = ns
                items.append(item)
                continue
            js = self._js_call(call, cat) if cat["exec"] else None
            if js is None:
                self.note_problem(f"request {ex.index}: tool {call.name!r} is not offered "
                                  f"(offered: {', '.join(self.inventory(ex.body))})")
                items.append({"type": "function_call", "id": self.new_id("fc"), "call_id": cid,
                              "name": call.name, "arguments": json.dumps(call.arguments)})
            else:
                script.append(js)
        if script:
            name, ns = cat["exec"]
            item = {"type": "custom_tool_call", "id": self.new_id("ctc"),
                    "call_id": self.new_id("call"), "name": name, "input": "\n".join(script)}
            if ns:
                item["namespace"] = ns
            items.append(item)
        rid = self.new_id("resp")
        base = {"id": rid, "object": "response", "model": ex.model, "output": []}
        events: list[tuple[str, dict[str, Any]]] = [
            ("response.created", {"type": "response.created",
                                  "response": {**base, "status": "in_progress"}})]
        for i, it in enumerate(items):
            events.append(("response.output_item.added", {"type": "response.output_item.added",
                                                          "output_index": i, "item": it}))
            if it["type"] == "message":
                events.append(("response.output_text.delta", {
                    "type": "response.output_text.delta", "item_id": it["id"],
                    "output_index": i, "content_index": 0, "delta": turn.text}))
            events.append(("response.output_item.done", {"type": "response.output_item.done",
                                                         "output_index": i, "item": it}))
        events.append(("response.completed", {"type": "response.completed", "response": {
            **base, "status": "completed", "output": items,
            "usage": {"input_tokens": usage["input"],
                      "input_tokens_details": {"cached_tokens": usage["cached"]},
                      "output_tokens": usage["output"],
                      "output_tokens_details": {"reasoning_tokens": usage["reasoning"]},
                      "total_tokens": usage["input"] + usage["output"]}}}))
        _send_sse(h, events)

    def error_body(self, fail: Fail) -> dict[str, Any]:
        typ = {429: "rate_limit_exceeded", 401: "invalid_api_key"}.get(fail.status,
                                                                        "server_error")
        return {"error": {"message": fail.message, "type": typ, "code": typ, "param": None}}


# --------------------------------------------------------------------------- Anthropic Messages


class MessagesServer(ScriptedServer):
    """The Anthropic Messages API as Claude Code uses it: ``POST /v1/messages`` (``?beta=true``),
    streamed (``message_start``, ``content_block_*``, ``message_delta``, ``message_stop``).
    Requests without tools (titles, summaries) and ``count_tokens`` are side requests."""

    protocol = "messages"

    def kind_of(self, method: str, path: str, body: dict[str, Any]) -> str | None:
        if method != "POST":
            return None
        if path.endswith("/v1/messages/count_tokens"):
            return "side"
        if path.endswith("/v1/messages"):
            return "agent" if body.get("tools") else "side"
        return None

    def send_side(self, h: BaseHTTPRequestHandler, ex: Exchange) -> None:
        if ex.path.split("?")[0].endswith("count_tokens"):
            _send_json(h, 200, {"input_tokens": max(1, len(json.dumps(ex.body)) // 4)})
            return
        turn = Turn(text="ok")
        usage = {"input": max(1, len(json.dumps(ex.body)) // 4), "cached": 0, "output": 1,
                 "reasoning": 0}
        if ex.body.get("stream"):
            self.send_turn(h, ex, turn, usage)
        else:
            _send_json(h, 200, {"id": self.new_id("msg"), "type": "message",
                                "role": "assistant", "model": ex.model,
                                "content": [{"type": "text", "text": "ok"}],
                                "stop_reason": "end_turn", "stop_sequence": None,
                                "usage": {"input_tokens": usage["input"], "output_tokens": 1}})

    def inventory(self, body: dict[str, Any]) -> list[str]:
        return [t.get("name", "") for t in body.get("tools", []) if isinstance(t, dict)]

    def tool_outputs(self, body: dict[str, Any]) -> list[ToolOutput]:
        names: dict[str, str] = {}
        out: list[ToolOutput] = []
        for msg in body.get("messages", []):
            content = msg.get("content")
            if not isinstance(content, list):
                continue
            for part in content:
                if not isinstance(part, dict):
                    continue
                if part.get("type") == "tool_use":
                    names[part.get("id", "")] = part.get("name", "")
                elif part.get("type") == "tool_result":
                    text, images = _text_of(part.get("content"))
                    cid = part.get("tool_use_id", "")
                    out.append(ToolOutput(call_id=cid, name=names.get(cid, ""), text=text,
                                          images=images, is_error=bool(part.get("is_error"))))
        return out

    def resolve(self, name: str, offered: list[str]) -> str | None:
        if name in offered:
            return name
        hits = [o for o in offered if o.endswith(f"__{name}")]
        return hits[0] if hits else None

    def first_event(self) -> bytes:
        ev = {"type": "message_start", "message": {
            "id": self.new_id("msg"), "type": "message", "role": "assistant", "content": [],
            "model": "scripted", "stop_reason": None, "stop_sequence": None,
            "usage": {"input_tokens": 1, "output_tokens": 1}}}
        return f"event: message_start\ndata: {json.dumps(ev)}\n\n".encode()

    def send_turn(self, h: BaseHTTPRequestHandler, ex: Exchange, turn: Turn,
                  usage: dict[str, int]) -> None:
        blocks: list[dict[str, Any]] = []
        if turn.reasoning:
            blocks.append({"type": "thinking", "thinking": turn.reasoning,
                           "signature": "scripted"})
        if turn.text:
            blocks.append({"type": "text", "text": turn.text})
        for call in turn.calls:
            name = self.resolve(call.name, ex.tools)
            if name is None:
                if ex.tools:  # side requests have no tools: nothing to resolve against
                    self.note_problem(f"request {ex.index}: tool {call.name!r} is not offered "
                                      f"(offered: {', '.join(ex.tools)})")
                name = call.name
            args = call.arguments if isinstance(call.arguments, dict) else {
                "input": call.arguments}
            blocks.append({"type": "tool_use", "id": self.new_id("toolu"), "name": name,
                           "input": args})
        uncached = usage["input"] - usage["cached"]
        events: list[tuple[str, dict[str, Any]]] = [("message_start", {
            "type": "message_start", "message": {
                "id": self.new_id("msg"), "type": "message", "role": "assistant",
                "content": [], "model": ex.model, "stop_reason": None, "stop_sequence": None,
                "usage": {"input_tokens": uncached, "cache_read_input_tokens": usage["cached"],
                          "cache_creation_input_tokens": 0, "output_tokens": 1}}})]
        for i, b in enumerate(blocks):
            start: dict[str, Any]
            if b["type"] == "text":
                start = {"type": "text", "text": ""}
                delta = {"type": "text_delta", "text": b["text"]}
            elif b["type"] == "thinking":
                start = {"type": "thinking", "thinking": ""}
                delta = {"type": "thinking_delta", "thinking": b["thinking"]}
            else:
                start = {"type": "tool_use", "id": b["id"], "name": b["name"], "input": {}}
                delta = {"type": "input_json_delta", "partial_json": json.dumps(b["input"])}
            events.append(("content_block_start", {"type": "content_block_start", "index": i,
                                                   "content_block": start}))
            events.append(("content_block_delta", {"type": "content_block_delta", "index": i,
                                                   "delta": delta}))
            if b["type"] == "thinking":
                events.append(("content_block_delta", {
                    "type": "content_block_delta", "index": i,
                    "delta": {"type": "signature_delta", "signature": "scripted"}}))
            events.append(("content_block_stop", {"type": "content_block_stop", "index": i}))
        stop = "tool_use" if turn.calls else "end_turn"
        events.append(("message_delta", {"type": "message_delta",
                                         "delta": {"stop_reason": stop, "stop_sequence": None},
                                         "usage": {"output_tokens": usage["output"]}}))
        events.append(("message_stop", {"type": "message_stop"}))
        _send_sse(h, events)

    def error_body(self, fail: Fail) -> dict[str, Any]:
        typ = {429: "rate_limit_error", 529: "overloaded_error", 401: "authentication_error",
               400: "invalid_request_error"}.get(fail.status, "api_error")
        return {"type": "error", "error": {"type": typ, "message": fail.message}}


# --------------------------------------------------------------------------- chat completions


class ChatServer(ScriptedServer):
    """OpenAI chat completions: ``POST {base_url}/chat/completions`` (a JSON reply, or a stream of
    ``chat.completion.chunk`` events when the request asks for ``stream``)."""

    protocol = "chat"

    @property
    def base_url(self) -> str:
        return self.url + "/v1"

    def kind_of(self, method: str, path: str, body: dict[str, Any]) -> str | None:
        if method == "POST" and path.endswith("/chat/completions"):
            return "agent"
        if method == "GET" and path.endswith("/models"):
            return "side"
        return None

    def send_side(self, h: BaseHTTPRequestHandler, ex: Exchange) -> None:
        _send_json(h, 200, {"object": "list", "data": [{"id": "scripted", "object": "model"}]})

    def inventory(self, body: dict[str, Any]) -> list[str]:
        return [t.get("function", {}).get("name", "") for t in body.get("tools", [])
                if isinstance(t, dict)]

    def tool_outputs(self, body: dict[str, Any]) -> list[ToolOutput]:
        names: dict[str, str] = {}
        out: list[ToolOutput] = []
        msgs = body.get("messages", [])
        for i, m in enumerate(msgs):
            for tc in m.get("tool_calls") or []:
                names[tc.get("id", "")] = tc.get("function", {}).get("name", "")
            if m.get("role") == "tool":
                text, images = _text_of(m.get("content"))
                # pictures of a tool result may follow as a user message
                nxt = msgs[i + 1] if i + 1 < len(msgs) else None
                if nxt and nxt.get("role") == "user" and isinstance(nxt.get("content"), list):
                    images += _text_of(nxt["content"])[1]
                cid = m.get("tool_call_id", "")
                out.append(ToolOutput(call_id=cid, name=names.get(cid, ""), text=text,
                                      images=images))
        return out

    def send_turn(self, h: BaseHTTPRequestHandler, ex: Exchange, turn: Turn,
                  usage: dict[str, int]) -> None:
        calls = []
        for c in turn.calls:
            if ex.tools and c.name not in ex.tools:
                self.note_problem(f"request {ex.index}: tool {c.name!r} is not offered "
                                  f"(offered: {', '.join(ex.tools)})")
            calls.append({"id": self.new_id("call"), "type": "function",
                          "function": {"name": c.name, "arguments": c.arguments if isinstance(
                              c.arguments, str) else json.dumps(c.arguments)}})
        msg: dict[str, Any] = {"role": "assistant", "content": turn.text or None}
        if turn.reasoning:
            msg["reasoning_content"] = turn.reasoning
        if calls:
            msg["tool_calls"] = calls
        finish = "tool_calls" if calls else "stop"
        u = {"prompt_tokens": usage["input"], "completion_tokens": usage["output"],
             "total_tokens": usage["input"] + usage["output"],
             "prompt_tokens_details": {"cached_tokens": usage["cached"]},
             "completion_tokens_details": {"reasoning_tokens": usage["reasoning"]}}
        cid = self.new_id("chatcmpl")
        if not ex.body.get("stream"):
            _send_json(h, 200, {"id": cid, "object": "chat.completion", "created": int(time.time()),
                                "model": ex.model, "usage": u,
                                "choices": [{"index": 0, "message": msg,
                                             "finish_reason": finish}]})
            return
        delta: dict[str, Any] = {"role": "assistant", "content": turn.text or ""}
        if calls:
            delta["tool_calls"] = [{"index": i, **c} for i, c in enumerate(calls)]
        chunks = [{"id": cid, "object": "chat.completion.chunk", "model": ex.model,
                   "choices": [{"index": 0, "delta": delta, "finish_reason": None}]},
                  {"id": cid, "object": "chat.completion.chunk", "model": ex.model,
                   "choices": [{"index": 0, "delta": {}, "finish_reason": finish}], "usage": u}]
        data = b"".join(f"data: {json.dumps(c)}\n\n".encode() for c in chunks) + b"data: [DONE]\n\n"
        h.send_response(200)
        h.send_header("content-type", "text/event-stream")
        h.send_header("content-length", str(len(data)))
        h.end_headers()
        h.wfile.write(data)


# --------------------------------------------------------------------------- a robot policy


_NUM = r"(-?\d+(?:\.\d+)?)"


def _parse_data(text: str) -> dict[str, Any]:
    """The structured result of a tool call: its JSON if the client showed JSON, else {}."""
    for chunk in (text, *text.splitlines()):
        chunk = chunk.strip()
        if chunk.startswith("{"):
            try:
                v = json.loads(chunk)
            except ValueError:
                continue
            if isinstance(v, dict):
                return v
    return {}


class LiftPolicy:
    """A scripted model that lifts an object with the baseline harness's tools, reading each tool
    result as a model would (JSON or the harness's text), one tool call per turn.

    ``screenshot`` -> ``list_objects`` -> ``locate`` -> ``gripper(open)`` -> ``set_target`` above
    the object (repeated while the result says it was clipped) -> ``execute`` -> down to the
    located centre -> ``execute`` -> ``gripper(close)`` -> up by ``lift_m`` -> ``execute`` ->
    ``end_episode``. ``stop_after`` ends the episode early after that many turns (a failing
    rollout). ``calls`` lists what it sent.
    """

    def __init__(self, lift_m: float = 0.12, approach_m: float = 0.06,
                 stop_after: int | None = None, text: bool = True) -> None:
        self.lift_m = lift_m
        self.approach_m = approach_m
        self.stop_after = stop_after
        self.text = text
        self.plan: list[tuple[str, Any]] = [("screenshot", {}), ("list_objects", {}),
                                            ("locate", None), ("gripper", {"action": "open"})]
        self.calls: list[Call] = []
        self.center: tuple[float, float, float] | None = None
        self.object = ""
        self.stage = 0  # index into the motion stages once located
        self.executed = False

    def _goal(self, stage: str) -> tuple[float, float, float]:
        assert self.center is not None
        x, y, z = self.center
        return {"approach": (x, y, z + self.approach_m), "descend": (x, y, z),
                "lift": (x, y, z + self.lift_m)}[stage]

    def _read_objects(self, text: str) -> list[str]:
        d = _parse_data(text)
        if isinstance(d.get("objects"), list):
            return [str(o) for o in d["objects"]]
        m = re.search(r"objects:\s*(.+)", text)
        return [s.strip() for s in m.group(1).split(",")] if m else []

    def _read_center(self, text: str) -> tuple[float, float, float] | None:
        d = _parse_data(text)
        if isinstance(d.get("center"), list) and len(d["center"]) == 3:
            return tuple(float(v) for v in d["center"])  # type: ignore[return-value]
        m = re.search(rf"centre \({_NUM}, {_NUM}, {_NUM}\)", text)
        return (float(m.group(1)), float(m.group(2)), float(m.group(3))) if m else None

    def _clipped(self, text: str) -> bool:
        d = _parse_data(text)
        if "clipped" in d:
            return bool(d["clipped"]) and float(d.get("remaining_m", 1.0)) > 0.002
        return "still to go" in text

    def next_call(self, ex: Exchange) -> Call | None:
        last = ex.last_output
        if self.plan:
            name, args = self.plan.pop(0)
            if name == "locate":
                objs = self._read_objects(last)
                self.object = objs[0] if objs else "cube"
                args = {"object": self.object}
            return Call(name, args)
        if self.center is None:
            # the result of locate is two calls back (gripper open came after it)
            for out in reversed(ex.outputs):
                c = self._read_center(out.text)
                if c is not None:
                    self.center = c
                    break
            if self.center is None:
                return Call("end_episode", {"summary": "could not locate the object"})
        stages = ("approach", "descend", "close", "lift", "end")
        while True:
            stage = stages[min(self.stage, len(stages) - 1)]
            if stage == "close":
                self.stage += 1
                return Call("gripper", {"action": "close"})
            if stage == "end":
                return Call("end_episode", {"summary": f"lifted the {self.object}"})
            if self.executed:  # this stage's execute has reported: next stage
                self.stage += 1
                self.executed = False
                continue
            prev = self.calls[-1] if self.calls else None
            if prev is not None and prev.name == "set_target" and not self._clipped(last):
                self.executed = True
                return Call("execute", {})
            x, y, z = self._goal(stage)
            return Call("set_target", {"x": round(x, 4), "y": round(y, 4), "z": round(z, 4)})

    def __call__(self, ex: Exchange) -> Turn:
        if self.calls and self.calls[-1].name == "end_episode":  # the episode is over
            summary = dict(self.calls[-1].arguments).get("summary", "")  # type: ignore[arg-type]
            return Turn(text=f"Episode over: {summary}." if self.text else "done")
        if self.stop_after is not None and len(self.calls) >= self.stop_after:
            call: Call | None = Call("end_episode", {"summary": "giving up"})
        else:
            call = self.next_call(ex)
        if call is None:
            return Turn(text="done")
        self.calls.append(call)
        return Turn(text=f"Next: {call.name}." if self.text else "", calls=[call])


# --------------------------------------------------------------------------- running rollouts


def run_with(job: Any, simulator: Any, interface: Any, agent: Any) -> Any:
    """Run :func:`hevo.core.rollout.run_rollout` for ``job`` in this process with these plugin
    instances (a simulator kept warm across tests, an agent built with a test's settings)."""
    from hevo.core.rollout import RolloutWorld, run_rollout

    class _Fixed(RolloutWorld):
        def get(self, kind: str, section: dict[str, Any]) -> Any:
            return {"simulator": simulator, "interface": interface, "agent": agent}[kind]

    return run_rollout(job, _Fixed())


_LLM_PLUGINS = {
    "agent": {"codex": "hevo.plugins.agents.codex:CodexAgent",
              "claude": "hevo.plugins.agents.claude:ClaudeAgent",
              "openai": "hevo.plugins.agents.openai:OpenAIAgent"},
    "optimizer": {"codex": "hevo.plugins.optimizers.codex:CodexOptimizer",
                  "claude": "hevo.plugins.optimizers.claude:ClaudeOptimizer"},
}


def llm_plugin_env(folder: Any) -> dict[str, str]:
    """Environment (``HEVO_PLUGINS``, ``PYTHONPATH``) under which the LLM agents and optimizers
    are registered in every process, worker processes included: a plugin module written to
    ``folder`` registers those the installed registry lacks (none once hevo's builtins list
    them). Tests set these variables before building a campaign."""
    from pathlib import Path

    from hevo.core.plugins import Registry

    reg = Registry()
    missing = {kind: {n: t for n, t in names.items() if n not in reg.names(kind)}
               for kind, names in _LLM_PLUGINS.items()}
    hooks = {"agent": "hevo_register_agents", "optimizer": "hevo_register_optimizers"}
    lines = ['"""Registers hevo\'s LLM agents for a test (written by llm_plugin_env)."""',
             "import importlib", "from hevo.core import hookimpl", ""]
    for kind, names in missing.items():
        lines += ["@hookimpl", f"def {hooks[kind]}():",
                  f"    targets = {sorted(names.values())!r}",
                  "    out = []", "    for t in targets:",
                  "        mod, _, cls = t.partition(':')",
                  "        out.append(getattr(importlib.import_module(mod), cls))",
                  "    return out", ""]
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "hevo_llm_test_plugins.py").write_text("\n".join(lines))
    plugins = [m for m in os.environ.get("HEVO_PLUGINS", "").split(",") if m.strip()]
    path = [str(folder), *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]]
    return {"HEVO_PLUGINS": ",".join([*plugins, "hevo_llm_test_plugins"]),
            "PYTHONPATH": os.pathsep.join(path)}


# --------------------------------------------------------------------------- network isolation


_CLONE_NEWNET = 0x40000000


def _bring_up_loopback() -> None:
    siocgifflags, siocsifflags, iff_up = 0x8913, 0x8914, 0x1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        req = struct.pack("16sH14s", b"lo", 0, b"\0" * 14)
        flags = struct.unpack("16sH", fcntl.ioctl(s, siocgifflags, req)[:18])[1]
        fcntl.ioctl(s, siocsifflags, struct.pack("16sH14s", b"lo", flags | iff_up, b"\0" * 14))


@contextlib.contextmanager
def loopback_only() -> Iterator[bool]:
    """Run the block with the calling thread in a new network namespace that has only loopback.

    Threads and processes started inside the block inherit it, so an agent CLI, the MCP bridge
    and a model server started there can reach each other on 127.0.0.1 and nothing else. Yields
    True when isolated; False (and changes nothing) where namespaces are not permitted, e.g. not
    root. On exit the thread returns to its original namespace.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        old = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    except OSError:
        yield False
        return
    try:
        if libc.unshare(_CLONE_NEWNET) != 0:
            yield False
            return
        try:
            _bring_up_loopback()
            yield True
        finally:
            if libc.setns(old, _CLONE_NEWNET) != 0:
                err = ctypes.get_errno()
                raise OSError(err, f"could not return to the original network namespace: "
                              f"{os.strerror(err)}")
    finally:
        os.close(old)
