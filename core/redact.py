"""Secrets never written: the one filter every file hevo writes passes through.

Two kinds of secret are removed from text and from JSON-like data (nested dicts and lists):

- **known formats**: OpenAI, Anthropic, GitHub, AWS, Google, Slack, Hugging Face, Stripe, GitLab,
  npm keys, JWTs, ``Authorization:`` credentials and bearer tokens, PEM private key blocks, the
  password of a URL's user part and secret-looking URL query parameters (``token=``,
  ``password=``, ...), and ``NAME=value`` / ``"name": "value"`` pairs whose name says secret
  (``*_TOKEN``, ``*PASSWORD*``, ``*SECRET*``, ``api_key``, ...);
- **the values of this process's secret environment variables**: every variable whose name looks
  secret (``*KEY*``, ``*TOKEN*``, ``*SECRET*``, ``*PASSWORD*``, ``*CREDENTIAL*``, ``*AUTH*``, ...)
  and whose value has 8 characters or more, in the forms a harness could print it: as is, JSON- or
  repr-escaped, URL-encoded, hex, and base64 (standard or URL-safe, at any byte alignment, so a
  value inside a longer base64 blob, such as ``Basic base64(user:pass)``, is found too).

A secret is replaced by ``[REDACTED:<what>]`` (for an environment value, ``<what>`` is the
variable's name, never its value). Redaction is idempotent and never lengthens a value that holds
no secret. Callers: :meth:`hevo.core.journal.Journal.append`, :mod:`hevo.core.records` (rollout
records and the cache), :mod:`hevo.core.evidence`; reports should call :func:`redact` on what
they render.

Cost: a cheap substring pre-check decides which patterns can match, so text without secrets
costs a few microseconds per KB (see ``docs/benchmarks.md``).
"""

from __future__ import annotations

import base64
import json
import os
import re
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar
from urllib.parse import quote, quote_plus

T = TypeVar("T")

#: the start of every replacement; a text holding it has been through a redactor
MARK = "[REDACTED"

#: environment variable names whose values are secret
SECRET_NAME = re.compile(
    r"KEY|TOKEN|SECRET|PASSWORD|PASSWD|PASSPHRASE|CREDENTIAL|AUTH|COOKIE|PRIVATE|SIGNATURE"
    r"|SESSION|_DSN|_PAT\b|_PAT_|^PAT_", re.IGNORECASE)
#: names that match :data:`SECRET_NAME` but name a place (a file, folder or socket), not a secret
_PLACE_NAME = re.compile(r"_(?:FILE|FILES|PATH|PATHS|DIR|DIRS|SOCK|SOCKET|HOME)$", re.IGNORECASE)
#: shortest environment value treated as a secret (shorter values match too much ordinary text)
MIN_SECRET_CHARS = 8

_B = r"(?<![A-Za-z0-9_\-])"  # a token starts here: not in the middle of a longer word
_E = r"(?![A-Za-z0-9_\-])"


@dataclass(frozen=True)
class _Rule:
    """A known secret format: ``anchors`` are substrings one of which every match contains
    (looked up first, in the lower-cased text when ``fold``), so most text skips the regex."""

    name: str
    pattern: re.Pattern[str]
    anchors: tuple[str, ...]
    fold: bool = False
    keep: int = 0  # number of leading groups kept (a header, a key name, a URL's user part)


def _rule(name: str, pattern: str, anchors: Iterable[str], *, fold: bool = False,
          keep: int = 0) -> _Rule:
    flags = re.IGNORECASE if fold else 0
    return _Rule(name, re.compile(pattern, flags), tuple(anchors), fold, keep)


_SECRET_WORDS = (r"password|passwd|passphrase|secret|token(?!s|iz)|api[_\-]?key|apikey"
                 r"|access[_\-]?key|private[_\-]?key|auth[_\-]?key|credentials?|session[_\-]?key")
# the value of a NAME=value pair: 8+ characters, at least one letter (``max_tokens: 20000``
# stays), not itself a redaction
_KV_VALUE = r"(?!\[REDACTED)(?=[^\s\"'`&,;<>(){}\[\]\\]*[A-Za-z])[^\s\"'`&,;<>(){}\[\]\\]{8,}"

RULES: tuple[_Rule, ...] = (
    _rule("private_key",
          r"-----BEGIN[A-Z0-9 ]*PRIVATE KEY(?: BLOCK)?-----[\s\S]*?"
          r"(?:-----END[A-Z0-9 ]*PRIVATE KEY(?: BLOCK)?-----|\Z)", ["-----BEGIN"]),
    _rule("anthropic", _B + r"sk-ant-[A-Za-z0-9_\-]{20,}", ["sk-ant-"]),
    _rule("openai", _B + r"sk-(?:proj-|svcacct-|admin-)?[A-Za-z0-9_\-]{20,}", ["sk-"]),
    _rule("stripe", _B + r"[sr]k_(?:live|test)_[A-Za-z0-9]{16,}", ["k_live_", "k_test_"]),
    _rule("github", _B + r"(?:gh[pousr]_[A-Za-z0-9]{30,}|github_pat_[A-Za-z0-9_]{30,})",
          ["ghp_", "gho_", "ghu_", "ghs_", "ghr_", "github_pat_"]),
    _rule("gitlab", _B + r"glpat-[A-Za-z0-9_\-]{20,}", ["glpat-"]),
    _rule("npm", _B + r"npm_[A-Za-z0-9]{36,}", ["npm_"]),
    # an access key id, and a 40-character secret printed shortly after it
    _rule("aws",
          r"(?<![A-Z0-9])(?:AKIA|ASIA|ABIA|ACCA)[A-Z0-9]{16}(?![A-Z0-9])"
          r"(?:[^\n]{0,100}?(?<![A-Za-z0-9/+])[A-Za-z0-9/+]{40}(?![A-Za-z0-9/+=]))?",
          ["AKIA", "ASIA", "ABIA", "ACCA"]),
    _rule("aws_secret",
          r"(aws[_\-.]?secret[_\-.]?(?:access[_\-.]?)?key\\?[\"']?\s*[:=]\s*\\?[\"']?)"
          r"[A-Za-z0-9/+=]{40}", ["aws"], fold=True, keep=1),
    _rule("google", _B + r"(?:AIza[0-9A-Za-z_\-]{35}|ya29\.[0-9A-Za-z_\-]{20,})", ["AIza", "ya29."]),
    _rule("slack", _B + r"(?:xox[baprse]-[0-9A-Za-z\-]{10,}|xapp-[0-9A-Za-z\-]{10,})"
          r"|hooks\.slack\.com/services/[A-Za-z0-9/]+", ["xox", "xapp-", "hooks.slack.com"]),
    _rule("huggingface", _B + r"hf_[A-Za-z0-9]{30,}", ["hf_"]),
    _rule("jwt", _B + r"eyJ[A-Za-z0-9_\-]{8,}\.eyJ[A-Za-z0-9_\-]{8,}\.[A-Za-z0-9_\-]{8,}", ["eyJ"]),
    # Authorization: Bearer|Basic|token <credential>, in headers, dicts and JSON
    _rule("authorization",
          r"(\b(?:proxy-)?authorization\\?[\"']?\s*[:=]\s*\\?[\"']?"
          r"(?:(?:bearer|basic|token|digest|bot)\s+)?)(?!\[REDACTED)[^\s\"'`,;\\]{6,}",
          ["authorization"], fold=True, keep=1),
    _rule("bearer", r"(\bbearer\s+)(?!\[REDACTED)[A-Za-z0-9._~+/\-]{8,}=*", ["bearer"], fold=True,
          keep=1),
    # scheme://user:password@host
    _rule("url_password", r"(\b[a-z][a-z0-9+.\-]*://[^:/?#@\s\"'<>]*:)(?!\[REDACTED)"
          r"[^@/?#\s\"'<>]+(?=@)", ["://"], fold=True, keep=1),
    # ?token=...&password=... (query and fragment parameters)
    _rule("url_param",
          r"([?&#;](?:[a-z0-9_\-.]*(?:password|passwd|pwd|pass|token|secret|api[_\-]?key|apikey"
          r"|auth|signature|sig|credential|session)[a-z0-9_\-.]*|key|code)=)(?!\[REDACTED)"
          r"[^&#\s\"'<>]+", ["="], fold=True, keep=1),
    # NAME=value, "name": "value", 'NAME': 'value' where the name says secret
    _rule("assignment",
          r"(\b[a-z0-9_.\-]*(?:" + _SECRET_WORDS + r")[a-z0-9_.\-]*\\?[\"']?\s*[:=]\s*\\?[\"']?)"
          + _KV_VALUE,
          ["pass", "secret", "token", "key", "credential"], fold=True, keep=1),
)


def is_secret_name(name: str) -> bool:
    """Whether an environment variable's name says its value is secret."""
    return bool(SECRET_NAME.search(name)) and not _PLACE_NAME.search(name)


def encoded_forms(value: str) -> list[str]:
    """The forms in which ``value`` may reach a file: as is, escaped, URL-encoded, hex and
    base64 (each alignment's part determined by the value alone). Forms shorter than
    :data:`MIN_SECRET_CHARS` are left out."""
    raw = value.encode()
    forms = [value, json.dumps(value)[1:-1], json.dumps(value, ensure_ascii=False)[1:-1],
             repr(value)[1:-1]]
    for q in (quote(value, safe=""), quote_plus(value, safe=""), quote(value)):
        forms += [q, re.sub(r"%[0-9A-F]{2}", lambda m: m.group(0).lower(), q)]
    forms += [raw.hex(), raw.hex().upper()]
    n = len(raw)
    for k in (0, 1, 2):
        enc = base64.b64encode(b"\0" * k + raw).decode()
        # characters that depend on the value's bits only: not on what precedes or follows it
        core = enc[-(-8 * k // 6): 8 * (k + n) // 6]
        forms += [core, core.replace("+", "-").replace("/", "_")]
    out: list[str] = []
    for f in forms:
        if len(f) >= MIN_SECRET_CHARS and f not in out:
            out.append(f)
    return out


class Redactor:
    """Removes known secret formats and the given secret values from text and JSON-like data.

    Args:
        env: the environment whose secret-looking variables' values are redacted
            (default: ``os.environ`` as it is now).
        values: more secrets to redact, as ``{value: label}`` (tokens hevo mints itself, such as
            an MCP bearer token).
    """

    def __init__(self, env: Mapping[str, str] | None = None,
                 values: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        secrets: dict[str, str] = {}
        for name, value in env.items():
            if is_secret_name(name) and _secret_value(value):
                secrets.setdefault(value, f"env:{name}")
        for value, label in (values or {}).items():
            if len(value) >= MIN_SECRET_CHARS:
                secrets.setdefault(value, label)
        self.names = tuple(sorted({label for label in secrets.values()}))
        forms: dict[str, str] = {}
        for value, label in secrets.items():
            for f in encoded_forms(value):
                forms.setdefault(f, label)
        # longest first, so a form that contains another is replaced whole
        self._forms = sorted(forms.items(), key=lambda kv: -len(kv[0]))

    def text(self, s: str) -> str:
        """``s`` with every secret replaced; ``s`` itself (the same object) when it holds none."""
        out = s
        for form, label in self._forms:
            if form in out:
                out = out.replace(form, f"{MARK}:{label}]")
        low: str | None = None
        for rule in RULES:
            hay = out
            if rule.fold:
                if low is None:
                    low = out.lower()
                hay = low
            if not any(a in hay for a in rule.anchors):
                continue
            repl = f"{MARK}:{rule.name}]"
            if rule.keep:
                new = rule.pattern.sub(lambda m, r=repl: m.group(1) + r, out)
            else:
                new = rule.pattern.sub(repl, out)
            if new != out:
                out, low = new, None
        return s if out == s else out

    def __call__(self, obj: T) -> T:
        """``obj`` with every string in it redacted: a str, or dicts, lists and tuples of
        JSON-like values, nested (keys too). Other values are returned as they are."""
        return self._walk(obj, False)  # type: ignore[no-any-return]

    def json(self, obj: Any) -> Any:
        """Like calling the redactor, but values that are not JSON types are first turned into
        strings (``str(value)``), as ``json.dumps(default=str)`` would write them."""
        return self._walk(obj, True)

    def _walk(self, obj: Any, stringify: bool) -> Any:
        if isinstance(obj, str):
            return self.text(obj)
        if isinstance(obj, dict):
            return {self._walk(k, stringify) if isinstance(k, str) else k: self._walk(v, stringify)
                    for k, v in obj.items()}
        if isinstance(obj, list | tuple):
            items = [self._walk(v, stringify) for v in obj]
            return items if isinstance(obj, list) or stringify else tuple(items)
        if obj is None or isinstance(obj, bool | int | float):
            return obj
        return self.text(str(obj)) if stringify else obj


def _secret_value(value: str) -> bool:
    if len(value) < MIN_SECRET_CHARS or not value.strip():
        return False
    # a variable that holds a path to an existing file or folder names a place, not a secret
    return not (value.startswith("/") and os.path.exists(value))


# ---------------------------------------------------------------------- the process's redactor
_LOCK = threading.Lock()
_DEFAULT: Redactor | None = None
_SNAPSHOT: dict[Any, Any] | None = None
_REGISTERED: dict[str, str] = {}


def default() -> Redactor:
    """The redactor of this process: the environment as it is now, plus registered values.
    Rebuilt when the environment changes (checked on every call: a dict comparison)."""
    global _DEFAULT, _SNAPSHOT
    # os.environ's own dict: comparing it is ~1 us, where decoding every item is ~50 us
    data = getattr(os.environ, "_data", None)
    current: dict[Any, Any] = data if isinstance(data, dict) else dict(os.environ)
    with _LOCK:
        if _DEFAULT is None or current != _SNAPSHOT:
            _SNAPSHOT = dict(current)
            _DEFAULT = Redactor(dict(os.environ), dict(_REGISTERED))
        return _DEFAULT


def register_secret(value: str, label: str = "token") -> None:
    """Redact ``value`` from everything this process writes from now on (for secrets hevo holds
    outside the environment, such as a rollout's MCP bearer token)."""
    global _DEFAULT
    if len(value) < MIN_SECRET_CHARS:
        return
    with _LOCK:
        if value not in _REGISTERED:
            _REGISTERED[value] = label
            _DEFAULT = None


def redact(obj: T) -> T:
    """``obj`` (a str, or JSON-like data) with secrets removed, by :func:`default`'s redactor."""
    return default()(obj)


def redact_json(obj: Any) -> Any:
    """Like :func:`redact`; values that are not JSON types become redacted strings."""
    return default().json(obj)
