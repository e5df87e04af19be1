"""Secrets never written: the one filter every file hevo writes passes through.

Two kinds of secret are removed from text and from JSON-like data (nested dicts and lists):

- **known formats**: OpenAI, Anthropic, GitHub, AWS, Google, Slack, Hugging Face, Stripe, GitLab,
  npm keys, JWTs, ``Authorization:`` credentials and bearer tokens, PEM private key blocks, the
  password of a URL's user part and secret-looking URL query parameters (``token=``,
  ``password=``, ...), and ``NAME=value`` / ``"name": "value"`` pairs whose name says secret
  (``*_TOKEN``, ``*PASSWORD*``, ``*SECRET*``, ``api_key``, ...);
- **the values of this process's secret environment variables**: every variable whose name looks
  secret (``*KEY*``, ``*TOKEN*``, ``*SECRET*``, ``*PASSWORD*``, ``*CREDENTIAL*``, ``*AUTH*``, ...)
  and whose value has 8 characters or more, in the forms a harness could print it: as is, JSON-
  or repr-escaped, reversed, URL-encoded, hex, and base64 (standard or URL-safe, at any byte
  alignment, so a value inside a longer base64 blob, such as ``Basic base64(user:pass)``, is
  found too).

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
#: the prefix of tokens hevo mints (an MCP endpoint's bearer token): redacted in any process,
#: registered or not, so mint them as ``TOKEN_PREFIX + secrets.token_urlsafe(32)``
TOKEN_PREFIX = "hevo_tok_"


def valid_text(s: str) -> str:
    """``s`` with every lone surrogate replaced by U+FFFD (valid text comes back unchanged:
    only a lone surrogate encodes to bytes that are not UTF-8)."""
    return s if s.isascii() else s.encode("utf-8", "surrogatepass").decode("utf-8", "replace")


@dataclass(frozen=True)
class _Rule:
    """A known secret format. Every match contains one of ``anchors`` (and one of ``needs``,
    when given), looked up first with ``in``, so most text never runs the regex. A ``fold``
    rule is written in lower case and runs on the lower-cased text (case-insensitive patterns
    are several times slower in ``re``); ``keep``: the first group is kept (a header, a name)."""

    name: str
    pattern: re.Pattern[str]
    anchors: tuple[str, ...]
    needs: tuple[str, ...] = ()
    fold: bool = False
    keep: bool = False
    #: the same pattern, case-insensitive, for the rare text whose lower-casing changes length
    anycase: re.Pattern[str] | None = None


def _rule(name: str, pattern: str, anchors: Iterable[str], *, needs: Iterable[str] = (),
          fold: bool = False, keep: bool = False) -> _Rule:
    return _Rule(name, re.compile(pattern), tuple(anchors), tuple(needs), fold, keep,
                 re.compile(pattern, re.IGNORECASE) if fold else None)


def _token(*prefixes: str) -> str:
    """Literal prefixes of a token that starts a word. The boundary is a look-behind placed
    after the literal: a pattern that starts with a literal lets ``re`` skip ahead to it."""
    return "(?:" + "|".join(f"{re.escape(p)}(?<![A-Za-z0-9_\\-]{re.escape(p)})"
                            for p in prefixes) + ")"


#: words that make a NAME in NAME=value secret: (the literal a match starts with, the rest,
#: the anchor: a substring every match holds, shared where that saves a scan of the text)
_SECRET_WORDS = (("pass", r"(?:word|wd|phrase)", "pass"), ("secret", "", "secret"),
                 ("token", r"(?!s|iz)", "token"), ("api", r"[_\-]?key", "key"),
                 ("access", r"[_\-]?key", "key"), ("private", r"[_\-]?key", "key"),
                 ("auth", r"[_\-]?key", "key"), ("credential", "", "credential"),
                 ("session", r"[_\-]?key", "key"))
# the value of a NAME=value pair: 8+ characters, at least one letter (``max_tokens: 20000``
# stays), not already a redaction (lower case: fold rules see lower-cased text)
_KV_VALUE = r"(?!\[redacted)(?=[^\s\"'`&,;<>(){}\[\]\\]*[a-z])[^\s\"'`&,;<>(){}\[\]\\]{8,}"

RULES: tuple[_Rule, ...] = (
    _rule("private_key",
          r"-----BEGIN[A-Z0-9 ]*PRIVATE KEY(?: BLOCK)?-----[\s\S]*?"
          r"(?:-----END[A-Z0-9 ]*PRIVATE KEY(?: BLOCK)?-----|\Z)", ["-----BEGIN"]),
    _rule("anthropic", _token("sk-ant-") + r"[A-Za-z0-9_\-]{20,}", ["sk-"]),
    _rule("openai", _token("sk-") + r"(?:proj-|svcacct-|admin-)?[A-Za-z0-9_\-]{20,}", ["sk-"]),
    _rule("stripe", _token("sk_live_", "sk_test_", "rk_live_", "rk_test_") + r"[A-Za-z0-9]{16,}",
          ["k_live_", "k_test_"]),
    _rule("github", _token("ghp_", "gho_", "ghu_", "ghs_", "ghr_") + r"[A-Za-z0-9]{30,}|"
          + _token("github_pat_") + r"[A-Za-z0-9_]{30,}",
          ["ghp_", "gho_", "ghu_", "ghs_", "ghr_", "github_pat_"]),
    _rule("gitlab", _token("glpat-") + r"[A-Za-z0-9_\-]{20,}", ["glpat-"]),
    _rule("npm", _token("npm_") + r"[A-Za-z0-9]{36,}", ["npm_"]),
    # an access key id, and a 40-character secret printed shortly after it on the same line
    _rule("aws",
          r"(?:AKIA|ASIA|ABIA|ACCA)(?<![A-Z0-9]....)[A-Z0-9]{16}(?![A-Z0-9])"
          r"(?:[^\n]{0,100}?(?<![A-Za-z0-9/+])[A-Za-z0-9/+]{40}(?![A-Za-z0-9/+=]))?",
          ["IA", "ACCA"]),
    _rule("aws_secret",
          r"(aws[_\-.]?secret[_\-.]?(?:access[_\-.]?)?key\\?[\"']?\s*[:=]\s*\\?[\"']?)"
          r"[a-z0-9/+=]{40}", ["aws"], fold=True, keep=True),
    _rule("google", _token("AIza") + r"[0-9A-Za-z_\-]{35}|" + _token("ya29.")
          + r"[0-9A-Za-z_\-]{20,}", ["AIza", "ya29."]),
    _rule("slack", _token("xoxb-", "xoxa-", "xoxp-", "xoxr-", "xoxs-", "xoxe-", "xapp-")
          + r"[0-9A-Za-z\-]{10,}|hooks\.slack\.com/services/[A-Za-z0-9/]+",
          ["xox", "xapp-", "hooks.slack.com"]),
    _rule("hevo", _token(TOKEN_PREFIX) + r"[A-Za-z0-9_\-]{16,}", [TOKEN_PREFIX]),
    _rule("huggingface", _token("hf_") + r"[A-Za-z0-9]{30,}", ["hf_"]),
    _rule("jwt", _token("eyJ") + r"[A-Za-z0-9_\-]{8,}\.eyJ[A-Za-z0-9_\-]{8,}\.[A-Za-z0-9_\-]{8,}",
          ["eyJ"]),
    # Authorization: Bearer|Basic|token <credential>, in headers, dicts and JSON
    _rule("authorization",
          r"(authorization\\?[\"']?\s*[:=]\s*\\?[\"']?(?:(?:bearer|basic|token|digest|bot)\s+)?)"
          r"(?!\[redacted)[^\s\"'`,;\\]{6,}", ["authorization"], fold=True, keep=True),
    _rule("bearer", r"(bearer(?<![a-z0-9_]bearer)\s+)(?!\[redacted)[a-z0-9._~+/\-]{8,}=*",
          ["bearer"], fold=True, keep=True),
    # scheme://user:password@host
    _rule("url_password", r"(://[^:/?#@\s\"'<>]*:)(?!\[redacted)[^@/?#\s\"'<>]+(?=@)", ["://"],
          needs=["@"], fold=True, keep=True),
    # ?token=...&password=... (query and fragment parameters)
    _rule("url_param",
          r"([?&#;](?:[a-z0-9_\-.]*(?:password|passwd|pwd|pass|token|secret|api[_\-]?key|apikey"
          r"|auth|signature|sig|credential|session)[a-z0-9_\-.]*|key|code)=)(?!\[redacted)"
          r"[^&#\s\"'<>]+", ["?"], needs=["="], fold=True, keep=True),
    # NAME=value, "name": "value", 'NAME': 'value' where the name says secret (the match starts
    # at the secret word, one rule per word so each starts with a literal; what precedes the
    # word in the name is outside the match and stays)
    *(_rule("assignment", r"(" + word + rest + r"[a-z0-9_.\-]*\\?[\"']?\s*[:=]\s*\\?[\"']?)"
            + _KV_VALUE, [anchor], needs=[":", "="], fold=True, keep=True)
      for word, rest, anchor in _SECRET_WORDS),
)


_Index = tuple[tuple[str, tuple[tuple[str, tuple[int, ...]], ...]], ...]
#: characters that anchors often share: one scan for the character (``memchr``) spares the
#: text a scan per anchor when it is absent (prose has no ``_``)
_GATES = ("_", "-", ".")


def _anchor_index(fold: bool) -> _Index:
    """Each anchor once, with the rules it may start, grouped under the first gate character
    it holds (``""``: no gate)."""
    index: dict[str, list[int]] = {}
    for i, rule in enumerate(RULES):
        if rule.fold == fold:
            for a in rule.anchors:
                index.setdefault(a, []).append(i)
    groups: dict[str, list[tuple[str, tuple[int, ...]]]] = {}
    for a, rules in index.items():
        gate = next((g for g in _GATES if g in a), "")
        groups.setdefault(gate, []).append((a, tuple(rules)))
    return tuple((g, tuple(v)) for g, v in groups.items())


_ANCHORS = _anchor_index(False)
_FOLD_ANCHORS = _anchor_index(True)


def _hits(index: _Index, text: str, into: set[int]) -> None:
    for gate, anchors in index:
        if not gate or gate in text:
            for a, rules in anchors:
                if a in text:
                    into.update(rules)


def is_secret_name(name: str) -> bool:
    """Whether an environment variable's name says its value is secret."""
    return bool(SECRET_NAME.search(name)) and not _PLACE_NAME.search(name)


def encoded_forms(value: str) -> list[str]:
    """The forms in which ``value`` may reach a file: as is, escaped, reversed, URL-encoded, hex
    and base64 (each alignment's part determined by the value alone). Forms shorter than
    :data:`MIN_SECRET_CHARS` are left out."""
    raw = value.encode()
    forms = [value, json.dumps(value)[1:-1], json.dumps(value, ensure_ascii=False)[1:-1],
             repr(value)[1:-1], value[::-1]]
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
        """``s`` with every secret replaced; ``s`` itself (the same object) when it holds none.
        A lone surrogate (text decoded from bytes that are not UTF-8, or an escape from JSON)
        becomes U+FFFD: nothing hevo writes holds text that a UTF-8 file cannot."""
        valid = valid_text(s)
        if valid != s:
            s = valid
        if len(s) < MIN_SECRET_CHARS:
            return s
        out = s
        for form, label in self._forms:
            if form in out:
                out = out.replace(form, f"{MARK}:{label}]")
        low = out.lower()
        hits: set[int] = set()
        _hits(_ANCHORS, out, hits)
        _hits(_FOLD_ANCHORS, low, hits)
        for i in sorted(hits):
            rule = RULES[i]
            if rule.needs and not any(c in (low if rule.fold else out) for c in rule.needs):
                continue
            new = self._apply(rule, out, low if rule.fold else out)
            if new is not out:
                out = new
                low = out.lower()
        return s if out == s else out

    @staticmethod
    def _apply(rule: _Rule, text: str, hay: str) -> str:
        """``text`` with ``rule``'s matches replaced (the same object when none), matching on
        ``hay`` (the text, or its lower-cased copy for a fold rule)."""
        repl = f"{MARK}:{rule.name}]"
        if rule.fold and len(hay) != len(text):  # lower() changed the length: spans differ
            assert rule.anycase is not None
            pattern, hay = rule.anycase, text
        else:
            pattern = rule.pattern
        pieces: list[str] = []
        pos = 0
        for m in pattern.finditer(hay):
            pieces += [text[pos:m.end(1) if rule.keep else m.start()], repl]
            pos = m.end()
        return "".join(pieces) + text[pos:] if pieces else text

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
    """Redact ``value`` from everything this process writes from now on (a secret hevo holds
    outside the environment). Only this process knows it: a token minted in a worker and
    written by the driver is found by its :data:`TOKEN_PREFIX` instead."""
    global _DEFAULT
    if len(value) < MIN_SECRET_CHARS:
        return
    with _LOCK:
        if value not in _REGISTERED:
            _REGISTERED[value] = label
            _DEFAULT = None

def forget_secret(value: str) -> None:
    """Stop redacting a value given to :func:`register_secret` (its rollout is over; keeps the
    list, which every text is searched for, from growing with every rollout)."""
    global _DEFAULT
    with _LOCK:
        if _REGISTERED.pop(value, None) is not None:
            _DEFAULT = None


def redact(obj: T) -> T:
    """``obj`` (a str, or JSON-like data) with secrets removed, by :func:`default`'s redactor."""
    return default()(obj)


def redact_json(obj: Any) -> Any:
    """Like :func:`redact`; values that are not JSON types become redacted strings."""
    return default().json(obj)

