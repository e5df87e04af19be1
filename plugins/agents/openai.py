"""Task agent ``openai``: a tool-calling loop over any OpenAI-compatible chat-completions endpoint.

It runs in the rollout's own process and calls the harness's tools directly (no MCP): the harness
prompt is the system message, the task the first user message, every harness tool a function.
Each model response is a turn on the timeline with its token usage; each tool call goes through
the session. Pictures a tool returns are sent as image content (a user message after the tool
results, the form every vision model accepts), and only the newest ``keep_images`` stay in the
context. Rate limits (429), overload and transient server errors are retried with exponential
backoff (``Retry-After`` honoured) within the rollout's time limit. Only the standard library is
used, so any endpoint that speaks chat completions works: OpenAI, vLLM, Ollama, LM Studio,
OpenRouter, a gateway.
"""

from __future__ import annotations

import base64
import json
import random
import time
import urllib.error
import urllib.request
from typing import TYPE_CHECKING, Any, Literal

from hevo.core import ExitReason, PluginConfig, PluginError, TaskAgent, Usage
from pydantic import Field

from ._cli import AgentCliError, api_key, clip, usage_of

if TYPE_CHECKING:
    from hevo.core import AgentSession

MIME = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg", "webp": "image/webp"}
RETRY_STATUS = frozenset({408, 409, 425, 429, 500, 502, 503, 504, 520, 522, 524, 529})

DEFAULT_USER_PROMPT = (
    "# Your task\n\n{instruction}\n\n"
    "Act only through the tools; you have at most {max_turns} tool calls. When the task is "
    "done, or cannot be done, end the episode with the end tool.\n"
)


class ModelApiError(AgentCliError):
    """The endpoint refused the request for good (after retries, or a non-retryable status)."""


class OpenAIAgent(TaskAgent):
    """Any chat-completions model as the task agent."""

    name = "openai"

    class Config(PluginConfig):
        model: str = Field(min_length=1, description="Model name the endpoint serves.")
        base_url: str = Field("https://api.openai.com/v1", min_length=1, description=(
            "Base URL of the endpoint; requests go to `{base_url}/chat/completions`."))
        api_key_env: str | None = Field("OPENAI_API_KEY", description=(
            "Environment variable holding the API key (sent as a bearer token); null for an "
            "endpoint that needs none."))
        headers: dict[str, str] = Field(default_factory=dict,
                                        description="Extra HTTP headers for every request.")
        temperature: float | None = Field(None, ge=0, le=2,
                                          description="Sampling temperature (null: default).")
        max_tokens: int | None = Field(None, ge=1, le=1_000_000, description=(
            "`max_completion_tokens` per response (null: the endpoint's default)."))
        reasoning_effort: str | None = Field(None, description=(
            "`reasoning_effort` for reasoning models (e.g. low, medium, high)."))
        parallel_tool_calls: bool | None = Field(None, description=(
            "`parallel_tool_calls` (null: not sent). Calls of one response run in order."))
        extra_body: dict[str, Any] = Field(default_factory=dict, description=(
            "More fields merged into every request body (provider-specific options)."))
        prompt_template: str = Field(DEFAULT_USER_PROMPT, min_length=1, description=(
            "The first user message; `{instruction}` is the task, `{max_turns}` the tool-call "
            "limit. The harness's operating guide is the system message."))
        images: Literal["user_message", "tool_content", "none"] = Field(
            "user_message", description=(
                "How pictures from tools reach the model: as image parts of a user message "
                "after the tool results (works everywhere), inside the tool message (some "
                "endpoints accept it), or not at all."))
        image_detail: Literal["auto", "low", "high"] = Field(
            "auto", description="`detail` of image parts.")
        keep_images: int = Field(4, ge=0, le=1000, description=(
            "Pictures kept in the context; older ones are replaced by a short note."))
        max_model_turns: int | None = Field(None, ge=1, le=100000, description=(
            "Model responses per rollout (null: twice the tool-call limit)."))
        nudges: int = Field(0, ge=0, le=10, description=(
            "Times the model is told to go on when it answers without a tool call before the "
            "episode ended (0: such an answer ends the rollout, as with the CLI agents)."))
        request_timeout_s: float = Field(300.0, gt=0, le=3600, description=(
            "Seconds one request may take (capped by the rollout's time left)."))
        max_retries: int = Field(6, ge=0, le=100, description=(
            "Retries of a request on 429, overload, 5xx and connection errors."))
        backoff_s: float = Field(1.0, gt=0, le=600, description=(
            "First retry delay; it doubles each retry (with jitter), or follows Retry-After."))
        backoff_max_s: float = Field(60.0, gt=0, le=3600, description="Longest retry delay.")

    config: Config

    network = "host"  # the model API

    def preflight(self) -> None:
        """Fail now, with the fix, if the API key is missing."""
        api_key(self.config.api_key_env, "openai")

    def sandbox_env(self) -> dict[str, str]:
        """The agent's process gets its own API key and nothing else of the environment."""
        try:
            key = api_key(self.config.api_key_env, "openai")
        except PluginError:  # reported by run(), in the agent's process
            return {}
        return {self.config.api_key_env: key} if self.config.api_key_env and key else {}

    # ------------------------------------------------------------------ the loop
    def run(self, session: AgentSession) -> None:
        c = self.config
        key = api_key(c.api_key_env, "openai")
        rng = random.Random(session.seed)
        tools = [{"type": "function", "function": {"name": t["name"],
                                                   "description": t["description"],
                                                   "parameters": t["input_schema"]}}
                 for t in session.tool_specs()]
        messages: list[dict[str, Any]] = [
            {"role": "system", "content": session.system_prompt},
            {"role": "user", "content": c.prompt_template.format(
                instruction=session.instruction.strip(), max_turns=session.max_turns)},
        ]
        cap = c.max_model_turns or 2 * session.max_turns
        model_turns = 0
        nudges = c.nudges
        while not session.done:
            if session.time_left() <= 0:
                session.end(ExitReason.time_limit, "rollout time limit reached")
                return
            if model_turns >= cap:
                session.end(ExitReason.turn_limit, f"{cap} model responses without the episode "
                            "ending (max_model_turns)")
                return
            body: dict[str, Any] = {"model": c.model, "messages": messages, "tools": tools,
                                    **c.extra_body}
            if c.temperature is not None:
                body["temperature"] = c.temperature
            if c.max_tokens is not None:
                body["max_completion_tokens"] = c.max_tokens
            if c.reasoning_effort:
                body["reasoning_effort"] = c.reasoning_effort
            if c.parallel_tool_calls is not None:
                body["parallel_tool_calls"] = c.parallel_tool_calls
            reply = self._complete(body, key, session, rng)
            if reply is None:  # time ran out while waiting or backing off
                session.end(ExitReason.time_limit, "rollout time limit reached while waiting for "
                            "the model")
                return
            model_turns += 1
            choice = (reply.get("choices") or [{}])[0]
            msg = choice.get("message") or {}
            text = _content_text(msg.get("content"))
            thinking = msg.get("reasoning_content") or msg.get("reasoning") or ""
            session.record_turn("\n\n".join(p for p in (str(thinking).strip(), text) if p),
                                _usage(reply.get("usage") or {}))
            calls = msg.get("tool_calls") or []
            assistant: dict[str, Any] = {"role": "assistant", "content": msg.get("content")}
            if calls:
                assistant["tool_calls"] = calls
            messages.append(assistant)
            if not calls:
                if choice.get("finish_reason") == "length":
                    session.record_error("the model's response was cut off (max_tokens)")
                if nudges > 0 and not session.done:
                    nudges -= 1
                    messages.append({"role": "user", "content": "The episode is not over. "
                                     "Continue with the tools, and end the episode with the end "
                                     "tool when the task is done."})
                    continue
                return
            pictures: list[dict[str, Any]] = []
            for call in calls:
                fn = call.get("function") or {}
                name = str(fn.get("name", ""))
                raw = fn.get("arguments") or "{}"
                try:
                    args = json.loads(raw) if isinstance(raw, str) else dict(raw)
                    if not isinstance(args, dict):
                        raise ValueError("arguments are not a JSON object")
                except ValueError as e:
                    session.record_error(f"tool call {name}: arguments are not a JSON object: "
                                         f"{clip(str(raw), 300)}")
                    messages.append({"role": "tool", "tool_call_id": call.get("id", ""),
                                     "content": f"error: the arguments are not valid JSON ({e})"})
                    continue
                res = session.call(name, args)
                images = [{"type": "image_url", "image_url": {
                    "url": f"data:{MIME.get(im.format, 'image/png')};base64,"
                           f"{base64.b64encode(im.data).decode()}", "detail": c.image_detail}}
                    for im in res.images] if c.images != "none" else []
                content: Any = res.text + (f"\n[{len(images)} image(s) attached]" if images
                                           else "")
                if images and c.images == "tool_content":
                    content = [{"type": "text", "text": content}, *images]
                    images = []
                messages.append({"role": "tool", "tool_call_id": call.get("id", ""),
                                 "content": content})
                if images:
                    pictures.append({"type": "text", "text": f"Image(s) from {name}:"})
                    pictures += images
            if pictures:
                messages.append({"role": "user", "content": pictures})
            _trim_images(messages, c.keep_images)

    # ------------------------------------------------------------------ HTTP
    def _complete(self, body: dict[str, Any], key: str | None, session: AgentSession,
                  rng: random.Random) -> dict[str, Any] | None:
        c = self.config
        url = c.base_url.rstrip("/") + "/chat/completions"
        headers = {"content-type": "application/json", "accept": "application/json",
                   **c.headers}
        if key:
            headers["authorization"] = f"Bearer {key}"
        data = json.dumps(body).encode()
        for attempt in range(c.max_retries + 1):
            left = session.time_left()
            if left <= 0:
                return None
            retry_after: float | None = None
            try:
                req = urllib.request.Request(url, data=data, headers=headers, method="POST")
                with urllib.request.urlopen(req, timeout=min(c.request_timeout_s, left)) as r:
                    return dict(json.loads(r.read()))
            except urllib.error.HTTPError as e:
                detail = _error_text(e)
                if e.code not in RETRY_STATUS:
                    raise ModelApiError(f"{url} answered HTTP {e.code}: {detail}") from None
                problem = f"HTTP {e.code}: {detail}"
                retry_after = _retry_after(e.headers.get("retry-after"))
            except OSError as e:  # URLError, timeouts, refused or reset connections
                reason = getattr(e, "reason", e)
                problem = f"{type(reason).__name__}: {reason}"
            except ValueError as e:
                problem = f"the reply is not JSON: {e}"
            if attempt >= c.max_retries:
                raise ModelApiError(f"{url} failed {attempt + 1} time(s); last: {problem}")
            delay = retry_after if retry_after is not None else \
                c.backoff_s * 2 ** attempt * (0.5 + rng.random())
            delay = min(delay, c.backoff_max_s)
            if delay >= session.time_left():
                session.record_error(f"model API {problem}; no time left to retry")
                return None
            session.record_error(f"model API {problem}; retry {attempt + 1}/{c.max_retries} in "
                                 f"{delay:.1f} s")
            time.sleep(delay)
        return None


def _content_text(content: Any) -> str:
    if isinstance(content, str):
        return content.strip()
    if isinstance(content, list):
        return "\n".join(str(p.get("text", "")) for p in content
                         if isinstance(p, dict) and p.get("type") == "text").strip()
    return ""


def _usage(u: dict[str, Any]) -> Usage:
    cached = (u.get("prompt_tokens_details") or {}).get("cached_tokens") or 0
    reasoning = (u.get("completion_tokens_details") or {}).get("reasoning_tokens") or 0
    return usage_of(u.get("prompt_tokens") or 0, cached, u.get("completion_tokens") or 0,
                    reasoning)


def _retry_after(value: str | None) -> float | None:
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        return None


def _error_text(e: urllib.error.HTTPError) -> str:
    try:
        raw = e.read().decode("utf-8", "replace")
    except OSError:
        return str(e.reason)
    try:
        err = json.loads(raw).get("error")
        if isinstance(err, dict):
            return clip(str(err.get("message") or err), 500)
    except (ValueError, AttributeError):
        pass
    return clip(raw or str(e.reason), 500)


def _trim_images(messages: list[dict[str, Any]], keep: int) -> None:
    """Keep only the newest ``keep`` image parts in the conversation."""
    seen = 0
    for m in reversed(messages):
        content = m.get("content")
        if not isinstance(content, list):
            continue
        for i in range(len(content) - 1, -1, -1):
            part = content[i]
            if isinstance(part, dict) and part.get("type") == "image_url":
                seen += 1
                if seen > keep:
                    content[i] = {"type": "text", "text": "[an earlier picture was removed to "
                                  "save context]"}
