"""Task agent ``openai``: a tool-calling loop over any OpenAI-compatible chat-completions endpoint.

It runs in the rollout's own process and calls the harness's tools directly (no MCP): the harness
prompt is the system message, the task the first user message, every harness tool a function.
Each model response is a turn on the timeline with its token usage; each tool call goes through
the session. Pictures a tool returns are sent as image content (a user message after the tool
results, the form every vision model accepts), and only the newest ``keep_images`` stay in the
context. Requests go through the official ``openai`` SDK (the ``openai`` extra), pointed at any
``base_url`` that speaks chat completions: OpenAI, vLLM, Ollama, LM Studio, OpenRouter, a gateway.
The SDK retries rate limits (429), overload, server errors, timeouts and dropped connections, with
this agent's backoff (``Retry-After`` honoured) and never past the rollout's time limit.
"""

from __future__ import annotations

import base64
import concurrent.futures
import json
import math
import random
from http import HTTPStatus
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from hevo.core import ExitReason, PluginConfig, PluginError, TaskAgent, Usage
from pydantic import Field

from ._cli import AgentCliError, api_key, clip, usage_of

if TYPE_CHECKING:
    from hevo.core import AgentSession

MIME = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg", "webp": "image/webp"}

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
    requires: ClassVar[tuple[str, ...]] = ("openai",)
    extra: ClassVar[str] = "openai"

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
            "Seconds one request may take (capped by the rollout's time left); a request that "
            "times out is retried."))
        max_retries: int = Field(6, ge=0, le=100, description=(
            "Retries of a request (by the openai SDK) on 408, 409, 429, 5xx, timeouts and "
            "connection errors."))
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
        retries = [0]
        client = self._client(key, session, random.Random(session.seed), retries)
        try:
            self._loop(session, client, key, retries)
        finally:
            client.close()

    def _loop(self, session: AgentSession, client: Any, key: str | None,
              retries: list[int]) -> None:
        c = self.config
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
            body: dict[str, Any] = {"model": c.model, "messages": messages, "tools": tools}
            if c.extra_body:
                body["extra_body"] = c.extra_body
            if c.temperature is not None:
                body["temperature"] = c.temperature
            if c.max_tokens is not None:
                body["max_completion_tokens"] = c.max_tokens
            if c.reasoning_effort:
                body["reasoning_effort"] = c.reasoning_effort
            if c.parallel_tool_calls is not None:
                body["parallel_tool_calls"] = c.parallel_tool_calls
            reply = self._complete(client, body, key, session, retries)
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

    # ------------------------------------------------------------------ the SDK
    def _client(self, key: str | None, session: AgentSession, rng: random.Random,
                retries: list[int]) -> Any:
        """An ``openai.OpenAI`` client for this rollout: the SDK retries (408, 409, 429, 5xx,
        connection errors, timeouts; ``Retry-After`` first) with hevo's backoff, and each retry
        is an error on the timeline (and counted in ``retries[0]``); a retry whose wait would
        outlast the rollout is cancelled."""
        import openai

        c = self.config

        class Client(openai.OpenAI):
            # The SDK's backoff is fixed (0.5 s doubling to 8 s, unseeded jitter): hevo's is the
            # spec's (backoff_s doubling, capped at backoff_max_s) with jitter from the rollout's
            # seed, so a rerun waits alike. (A private hook of the SDK, hence the exact pin.)
            def _calculate_retry_timeout(self, remaining_retries: int, options: Any,
                                         response_headers: Any = None) -> float:
                hint = self._parse_retry_after_header(response_headers)
                if hint is not None and math.isfinite(hint) and hint >= 0:
                    return min(hint, c.backoff_max_s)
                n = options.get_max_retries(self.max_retries) - remaining_retries
                return float(min(c.backoff_s * 2 ** min(n, 60) * (0.5 + rng.random()),
                                 c.backoff_max_s))

        def on_retry(ev: openai.RetryEvent) -> None:
            retries[0] += 1
            problem = {"http": f"HTTP {ev.status_code} {_phrase(ev.status_code)}".rstrip(),
                       "timeout": "request timed out",
                       "connection": "connection failed"}.get(ev.reason, ev.reason)
            if ev.planned_delay >= session.time_left():
                session.record_error(f"model API {problem}; no time left to retry")
                raise concurrent.futures.CancelledError  # the SDK stops retrying on it
            session.record_error(f"model API {problem}; retry {ev.attempt}/"
                                 f"{ev.max_attempts - 1} in {ev.planned_delay:.1f} s")

        # no key: a placeholder the SDK wants, and the Authorization header omitted per request
        return Client(api_key=key or "unused", base_url=c.base_url.rstrip("/"),
                      default_headers=c.headers or None, max_retries=c.max_retries,
                      timeout=c.request_timeout_s, on_retry=on_retry)

    def _complete(self, client: Any, kwargs: dict[str, Any], key: str | None,
                  session: AgentSession, retries: list[int]) -> dict[str, Any] | None:
        """One chat completion (the SDK retrying), as a dict; None when the rollout's time ran
        out first. A refusal or the last failure raises :class:`ModelApiError` with the fix."""
        import openai

        c = self.config
        url = c.base_url.rstrip("/") + "/chat/completions"
        left = session.time_left()
        if left <= 0:
            return None
        timeout = min(c.request_timeout_s, left)
        retries[0] = 0
        try:
            reply = client.chat.completions.create(
                **kwargs, timeout=timeout,
                extra_headers=None if key else {"Authorization": openai.omit})
        except concurrent.futures.CancelledError:  # no time left to retry (see on_retry)
            return None
        except openai.APIStatusError as e:
            detail = _error_detail(e)
            if e.status_code in (401, 403):
                env = c.api_key_env
                fix = (f"the key in ${env} was refused; fix: export {env}=<a key this endpoint "
                       "accepts>, or set `api_key_env:` to the variable that holds it"
                       if env else "the endpoint wants an API key and `api_key_env` is null; "
                       "fix: set `api_key_env:` to the variable that holds the key")
                raise ModelApiError(f"{url} answered HTTP {e.status_code}: {detail}; {fix}"
                                    ) from None
            raise ModelApiError(f"{url} answered HTTP {e.status_code}: {detail}"
                                f"{_after(retries)}") from None
        except openai.APITimeoutError:
            if session.time_left() <= 0:
                return None
            raise ModelApiError(f"{url}: no answer within {timeout:g} s (request_timeout_s, "
                                f"capped by the rollout's time left){_after(retries)}") from None
        except openai.APIConnectionError as e:
            cause = e.__cause__ or e
            raise ModelApiError(f"{url}: cannot connect ({type(cause).__name__}: {cause}"
                                f"){_after(retries)}; fix: check `base_url` and that the endpoint "
                                "is up") from None
        except openai.OpenAIError as e:  # a reply the SDK cannot read, say
            raise ModelApiError(f"{url}: {type(e).__name__}: {clip(str(e), 500)}") from None
        return dict(reply.model_dump(mode="json", exclude_none=True))


def _phrase(status: int | None) -> str:
    try:
        return HTTPStatus(status or 0).phrase
    except ValueError:
        return ""


def _after(retries: list[int]) -> str:
    """', after N attempts' for a request the SDK retried."""
    return f", after {retries[0] + 1} attempts" if retries[0] else ""


def _error_detail(e: Any) -> str:
    """The endpoint's own error message (``{"error": {"message": ...}}``), else its reply text."""
    body = e.body
    if isinstance(body, dict):
        err = body.get("error", body)
        if isinstance(err, dict) and err.get("message"):
            return clip(str(err["message"]), 500)
    try:
        text = e.response.text
    except Exception:
        text = ""
    return clip(text or str(e.message), 500)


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
