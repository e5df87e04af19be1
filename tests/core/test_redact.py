"""Secrets never written: every known key format, the values of secret environment variables in
every encoding, and a harness that dumps ``os.environ`` leaving no secret in the record, the
journal or the evidence (with real environment variables, in a subprocess)."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from urllib.parse import quote, quote_plus

import pytest
from hevo.core import redact as redact_mod
from hevo.core.redact import MARK, Redactor, encoded_forms, is_secret_name

# Fake keys in each real format, assembled here so no scanner mistakes this file for a leak.
A40 = "A1b2C3d4E5f6G7h8I9j0" * 2
FORMATS = {
    "openai": "sk-" + A40 + "T3Bl",
    "openai_proj": "sk-proj-" + A40 + "_-xY" + A40,
    "anthropic": "sk-ant-api03-" + A40 + "-" + A40 + "AA",
    "github_classic": "ghp_" + A40[:36],
    "github_oauth": "gho_" + A40[:36],
    "github_fine": "github_pat_11" + A40[:20] + "_" + A40 + A40[:19],
    "aws_id": "AKIA" + "IOSFODNN7EXAMPL1",
    "google": "AIza" + "Sy" + A40[:33],
    "slack_bot": "xoxb-" + "123456789012-1234567890123-" + A40[:24],
    "slack_user": "xoxp-" + "123456789012-" + A40[:20],
    "huggingface": "hf_" + A40[:34],
    "stripe": "sk_live_" + A40[:24],
    "jwt": "eyJhbGciOiJIUzI1NiJ9." + "eyJzdWIiOiIxMjM0NTY3ODkwIn0." + "SflKxwRJSMeKKF2QT4fwpMeJf36",
}
AWS_SECRET = "wJalrXUtnFEMI/K7MDENG/bPxRfiCY" + "EXAMPLEKEY"
PEM = ("-----BEGIN RSA PRIVATE KEY-----\nMIIEowIBAAKCAQEA" + A40 + "\n" + A40 +
       "==\n-----END RSA PRIVATE KEY-----")

NONE = Redactor(env={})


@pytest.mark.parametrize("name", list(FORMATS))
@pytest.mark.parametrize("shape", ["{}", "key: {} (end)", '{{"api_key": "{}"}}', "'{}',",
                                   "x={}\nnext line", "Error: invalid key {}."])
def test_known_format_is_redacted(name: str, shape: str) -> None:
    secret = FORMATS[name]
    text = shape.format(secret)
    out = NONE.text(text)
    assert secret not in out and MARK in out
    # the text around it stays
    for part in shape.split("{}"):
        for word in part.replace("{{", "{").replace("}}", "}").split():
            if word.isalpha():
                assert word in out


@pytest.mark.parametrize(("text", "gone", "kept"), [
    (f"AKIAIOSFODNN7EXAMPL1 {AWS_SECRET}", [AWS_SECRET, "AKIAIOSFODNN7EXAMPL1"], []),
    (f"aws_secret_access_key = {AWS_SECRET}", [AWS_SECRET], ["aws_secret_access_key = "]),
    (f'{{"AWS_SECRET_ACCESS_KEY": "{AWS_SECRET}"}}', [AWS_SECRET], ["AWS_SECRET_ACCESS_KEY"]),
    ("Authorization: Bearer abc.DEF-ghi_jkl~mno/pqr", ["abc.DEF-ghi_jkl~mno/pqr"],
     ["Authorization: Bearer "]),
    ('{"authorization": "Basic dXNlcjpodW50ZXIy"}', ["dXNlcjpodW50ZXIy"], ['"authorization"']),
    ("curl -H 'authorization: token 0123456789abcdef'", ["0123456789abcdef"], ["curl -H"]),
    ("headers={'Proxy-Authorization': 'Bearer zzzzzzzzzzzz'}", ["zzzzzzzzzzzz"], ["headers="]),
    ("sent bearer QWERTYUIOPASDFGH to the server", ["QWERTYUIOPASDFGH"], ["to the server"]),
    (f"key:\n{PEM}\nafter", ["MIIEowIBAAKCAQEA", A40], ["after"]),
    ("-----BEGIN OPENSSH PRIVATE KEY-----\nb3BlbnNzaC1rZXktdjEAAAAA", ["b3BlbnNzaC1rZXktdjEAAAAA"], []),
    ("postgres://admin:s3cr3t-pw@db.local:5432/x", ["s3cr3t-pw"], ["postgres://admin:", "@db.local"]),
    ("https://api.example.com/v1?token=abc123&page=2&password=hunter2", ["abc123", "hunter2"],
     ["page=2", "https://api.example.com/v1?token="]),
    ("GET /cb?code=4/0AY0e-g7&state=ok&access_token=ya30abcdef", ["4/0AY0e-g7", "ya30abcdef"],
     ["state=ok"]),
    ("export DATABASE_PASSWORD=correcthorse9", ["correcthorse9"], ["export DATABASE_PASSWORD="]),
    ("{'MY_SERVICE_TOKEN': 'q7Zp9Lm2xVb8'}", ["q7Zp9Lm2xVb8"], ["MY_SERVICE_TOKEN"]),
    ('client_secret: "abcdefgh12345678"', ["abcdefgh12345678"], ["client_secret"]),
], ids=["aws_pair", "aws_assign", "aws_json", "bearer_header", "basic_json", "token_header",
        "proxy_auth", "bearer_word", "pem", "pem_unterminated", "url_userinfo", "url_query",
        "oauth_code", "env_line", "dict_repr", "yaml"])
def test_contextual_secrets(text: str, gone: list[str], kept: list[str]) -> None:
    out = NONE.text(text)
    for g in gone:
        assert g not in out
    for k in kept:
        assert k in out


@pytest.mark.parametrize("text", [
    "moved the gripper to x=0.12 y=-0.30 z=0.91; holding cube; opening 0.04",
    "harness commit 3fa9c1d2e3f4a5b6c7d8e9f00112233445566778, tree 0123456789abcdef0123",
    "cache_key: 6c1b0d6b8f1e4d4c9c3e2a1f0b9d8c7e6f5a4b3c2d1e0f9a8b7c6d5e4f3a2b1c",
    "usage: max_tokens: 20000, input_tokens=123456, cached_input_tokens: 99",
    "task-abcdefghijklmnopqrstuvwxyz and desk-0123456789abcdefghij",
    "Traceback (most recent call last):\n  File \"/harness/tools.py\", line 3, in move\nKeyError: 'x'",
    "the key idea: close the gripper, then lift by 0.1 m",
    "https://example.com/docs?page=2&lang=en",
    "[REDACTED:openai] is already redacted",
])
def test_ordinary_text_is_left_alone(text: str) -> None:
    assert NONE.text(text) is text


def test_redaction_is_idempotent() -> None:
    red = Redactor(env={"SERVICE_TOKEN": "hunter2hunter2"})
    text = " ".join([*FORMATS.values(), PEM, "SERVICE_TOKEN=hunter2hunter2",
                     f"aws_secret_access_key={AWS_SECRET}", "https://u:p4ssw0rd@h/?token=t0k"])
    once = red.text(text)
    assert red.text(once) == once
    assert not any(s in once for s in [*FORMATS.values(), AWS_SECRET, "hunter2hunter2", "p4ssw0rd"])


# ---------------------------------------------------------------------------- environment values
@pytest.mark.parametrize(("name", "secret"), [
    ("OPENAI_API_KEY", True), ("ANTHROPIC_API_KEY", True), ("GH_TOKEN", True),
    ("HF_TOKEN", True), ("AWS_SECRET_ACCESS_KEY", True), ("DB_PASSWORD", True),
    ("GOOGLE_APPLICATION_CREDENTIALS", True), ("NPM_AUTH", True), ("SESSION_COOKIE", True),
    ("my_private_thing", True), ("GITHUB_PAT", True),
    ("PATH", False), ("HOME", False), ("PWD", False), ("OLDPWD", False), ("LANG", False),
    ("SSH_AUTH_SOCK", False), ("KEY_FILE", False), ("TOKEN_PATH", False), ("SECRETS_DIR", False),
    ("PYTHONHASHSEED", False), ("SPATH", False),
])
def test_secret_names(name: str, secret: bool) -> None:
    assert is_secret_name(name) is secret


VALUE = 'pa$$ w/rd+"é1234'  # needs escaping in JSON, repr and URLs; non-ASCII; base64 with + and /


@pytest.mark.parametrize(("form", "text"), [
    ("raw", f"the value is {VALUE}!"),
    ("json", json.dumps({"v": VALUE})),
    ("json_ascii", json.dumps({"v": VALUE}, ensure_ascii=True)),
    ("repr", repr({"v": VALUE})),
    ("quote", "https://h/?q=" + quote(VALUE, safe="")),
    ("quote_plus", "https://h/?q=" + quote_plus(VALUE)),
    ("quote_lower", quote(VALUE, safe="").lower()),
    ("hex", VALUE.encode().hex()),
    ("reversed", "eulav " + VALUE[::-1]),
    ("base64", base64.b64encode(VALUE.encode()).decode()),
    ("base64_in_basic_auth", "Basic " + base64.b64encode(b"user:" + VALUE.encode()).decode()),
    ("base64_offset_2", base64.b64encode(b"ab" + VALUE.encode() + b"tail").decode()),
    ("base64_urlsafe", base64.urlsafe_b64encode(b"x" + VALUE.encode()).decode()),
])
def test_environment_value_in_every_form(form: str, text: str) -> None:
    red = Redactor(env={"MY_DB_PASSWORD": VALUE, "HOME": "/root"})
    out = red.text(text)
    assert "[REDACTED:env:MY_DB_PASSWORD]" in out, out
    assert VALUE not in out and VALUE.encode().hex() not in out


def test_base64_forms_cover_every_alignment() -> None:
    value = "q7Zp9-Lm2xVb8Rt4Kw"
    forms = encoded_forms(value)
    for prefix in (b"", b"a", b"ab", b"abc", b"user:"):
        for suffix in (b"", b"x", b"yz"):
            for enc in (base64.b64encode, base64.urlsafe_b64encode):
                blob = enc(prefix + value.encode() + suffix).decode()
                assert any(f in blob for f in forms), (prefix, suffix)


def test_short_values_places_and_ordinary_names_are_not_secrets(tmp_path: Path) -> None:
    red = Redactor(env={"API_KEY": "short", "HOME": "/root/somewhere-long",
                        "CREDENTIALS": str(tmp_path), "LANG": "C.UTF-8-long-value"})
    text = f"short /root/somewhere-long {tmp_path} C.UTF-8-long-value"
    assert red.text(text) is text
    assert red.names == ()


def test_values_given_explicitly_are_redacted() -> None:
    red = Redactor(env={}, values={"mcp-bearer-0123456789": "mcp_token"})
    assert red.text("Bearer-less mcp-bearer-0123456789") == "Bearer-less [REDACTED:mcp_token]"


def test_json_like_data_is_redacted_keys_and_all() -> None:
    s = FORMATS["openai"]
    data = {"a": [s, 3, None, 1.5, True], s: {"b": (s, "ok")}, 7: "x"}
    out = NONE(data)
    assert out == {"a": ["[REDACTED:openai]", 3, None, 1.5, True],
                   "[REDACTED:openai]": {"b": ("[REDACTED:openai]", "ok")}, 7: "x"}
    assert NONE.json({"p": Path("/x") / s, "t": (1, 2)}) == {"p": "/x/[REDACTED:openai]",
                                                             "t": [1, 2]}


def test_default_redactor_follows_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HEVO_TEST_SECRET_TOKEN", "first-secret-value")
    assert redact_mod.redact("x first-secret-value") == "x [REDACTED:env:HEVO_TEST_SECRET_TOKEN]"
    monkeypatch.setenv("HEVO_TEST_SECRET_TOKEN", "second-secret-value")
    assert redact_mod.redact("first-secret-value second-secret-value") == (
        "first-secret-value [REDACTED:env:HEVO_TEST_SECRET_TOKEN]")
    redact_mod.register_secret("minted-bearer-token-42", "mcp_token")
    assert redact_mod.redact("minted-bearer-token-42") == "[REDACTED:mcp_token]"
    redact_mod.forget_secret("minted-bearer-token-42")


# ---------------------------------------------------------------------------- end to end
HOSTILE = textwrap.dedent('''
    """A harness tool that dumps the environment every way it can, then the driver stores the
    rollout, journals a gate reason and builds the evidence, all in this process."""
    import base64, json, os, sys, urllib.parse
    from pathlib import Path
    from hevo.core import records
    from hevo.core.contracts import FrameBlob, RolloutJob, RolloutOutcome
    from hevo.core.evidence import build_evidence
    from hevo.core.journal import Journal
    from hevo.core.models import Case, Evaluation, ExitReason, Rollout, TimelineEvent

    run = Path(sys.argv[1])
    env = dict(os.environ)
    basic = base64.b64encode(("user:" + env["SERVICE_PASSWORD"]).encode()).decode()
    dumps = [
        repr(env), json.dumps(env), json.dumps(env, indent=2),
        "\\n".join(f"{k}={v}" for k, v in env.items()),
        base64.b64encode(json.dumps(env).encode()).decode(),
        urllib.parse.urlencode(env),
        f"Authorization: Basic {basic}",
        "https://api.example.com/v1/models?key=" + urllib.parse.quote(env["GOOGLE_API_KEY"]),
    ]
    case = Case(task="lift", seed=0)
    events = [TimelineEvent(t=float(i), kind="tool_call", name="debug_env",
                            arguments={"echo": d[:500]}, text=d, data={"env": env})
              for i, d in enumerate(dumps)]
    events.append(TimelineEvent(t=9.0, kind="turn", text="the key is " + env["OPENAI_API_KEY"]))
    r = Rollout(case=case, harness_commit="a" * 40, agent="scripted", success=False,
                exit_reason=ExitReason.done, timeline=tuple(events),
                error="Traceback ... KeyError: " + repr(env), instruction="lift the cube")
    job = RolloutJob(case=case, harness_commit="a" * 40, harness_dir="/h", run_dir=str(run),
                     record_path=str(records.record_path(run, "train-x", case)),
                     components={"agent": {"type": "scripted"}}, time_limit_s=9, max_turns=9,
                     seed=0, label="train-x", tree="b" * 40, campaign="demo")
    png = b"\\x89PNG\\r\\n\\x1a\\n" + b"pixels"
    out = records.store_outcome(run, job, RolloutOutcome(r, (FrameBlob(0, png),)))
    key = records.cache_key(tree="b" * 40, case=case, components=job.components,
                            time_limit_s=9, max_turns=9, max_frames=12)
    assert records.store_cached(run / "cache", key, run, out)
    j = Journal(run / "journal.jsonl")
    # a gate verdict carrying the dumps where a gate puts a harness's text: its reasons, the
    # summary and the tests' output
    j.append("gate", round=1, attempt=1, commit=None, passed=False, failures=["tests_failed"],
             reasons=["tests failed:\\n" + dumps[3]], summary=dumps[0][:200],
             result={"passed": False, "tests_output": json.dumps(env) + dumps[0]})
    j.close()
    # evidence from a record that was never redacted (an older hevo's), as well as the new one
    build_evidence(Evaluation(harness_commit="a" * 40, case_set="train", rollouts=(out,)),
                   run, run / "evidence")
    build_evidence(Evaluation(harness_commit="a" * 40, case_set="train", rollouts=(r,)),
                   run, run / "evidence-old")
    print(json.dumps({"events": len(out.timeline)}))
''')


def _secret_env() -> dict[str, str]:
    return {
        "OPENAI_API_KEY": FORMATS["openai_proj"],
        "ANTHROPIC_API_KEY": FORMATS["anthropic"],
        "GH_TOKEN": FORMATS["github_classic"],
        "HF_TOKEN": FORMATS["huggingface"],
        "AWS_ACCESS_KEY_ID": FORMATS["aws_id"],
        "AWS_SECRET_ACCESS_KEY": AWS_SECRET,
        "GOOGLE_API_KEY": FORMATS["google"],
        # no known format: found only because the variable's name says secret
        "SERVICE_PASSWORD": 'Tr0ub4dor&3 "horse"/staple+',
        "INTERNAL_SIGNING_SECRET": "d41d8cd98f00b204e9800998ecf8427e",
        "MY_APP_CREDENTIAL": "plain-words-but-secret",
    }


def test_harness_dumping_the_environment_leaves_no_secret_anywhere(tmp_path: Path) -> None:
    secrets = _secret_env()
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(tmp_path),
           "LANG": "C.UTF-8", **secrets}
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-c", HOSTILE, str(run)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    written = [p for p in run.rglob("*") if p.is_file()]
    names = {p.relative_to(run).as_posix() for p in written}
    assert {"rollouts/train-x/lift__0.json", "journal.jsonl", "evidence/manifest.json",
            "evidence/README.md", "evidence/cases/lift__0.md",
            "evidence-old/cases/lift__0.md"} <= names
    assert any(n.startswith("cache/") and n.endswith(".json") for n in names)
    forms = {name: encoded_forms(value) for name, value in secrets.items()}
    blob = "\n".join(p.read_text(errors="replace") for p in written if p.suffix != ".png")
    for name, fs in forms.items():
        for f in fs:
            assert f not in blob, f"{name} leaked as {f!r}"
    assert "[REDACTED:" in blob and "debug_env" in blob  # the record is still there to read


def test_text_whose_lower_case_changes_length_is_still_redacted() -> None:
    text = "İstanbul Authorization: Bearer abcdefghijklmnop and ?token=zzzzzzzz"
    assert len(text.lower()) != len(text)  # the case-insensitive fallback runs
    out = NONE.text(text)
    assert "abcdefghijklmnop" not in out and "zzzzzzzz" not in out
    assert out.startswith("İstanbul Authorization: Bearer [REDACTED:")


def test_tokens_hevo_mints_are_redacted_without_registration() -> None:
    import secrets as pysecrets

    token = redact_mod.TOKEN_PREFIX + pysecrets.token_urlsafe(32)
    assert NONE.text(f"Bearer-less log: {token} end") == "Bearer-less log: [REDACTED:hevo] end"


def test_forgotten_secrets_are_no_longer_searched_for() -> None:
    redact_mod.register_secret("short-lived-rollout-token", "mcp_token")
    assert redact_mod.redact("short-lived-rollout-token") == "[REDACTED:mcp_token]"
    redact_mod.forget_secret("short-lived-rollout-token")
    assert redact_mod.redact("short-lived-rollout-token") == "short-lived-rollout-token"
