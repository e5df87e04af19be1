"""Odd values from untrusted parties must never stop, wedge or corrupt a campaign.

A journal line that fails validation stops a campaign (``JournalError``), and a record that
cannot be written or read back breaks the run, its resume and its reports. Every value an
untrusted party hands hevo (the task agent's frames, the harness's tool results, the
optimizer's commit and message, the usage numbers a CLI reports) may be anything JSON or git
can carry: lone surrogates (in keys too), NaN and infinities, huge and negative integers,
control characters, nesting past what a JSON reader takes. The campaign must finish with the
control's verdicts, and everything it wrote must read back: the journal (reopened, as a resume
does), every record (as resume and the cache read them), and the reports.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from redteam import World, control_ops, hostile, set_agent

Check = Callable[..., None]
Make = Callable[..., World]


def _strings(obj: Any) -> list[str]:
    if isinstance(obj, str):
        return [obj]
    if isinstance(obj, dict):
        return [s for k, v in obj.items() for s in (*_strings(k), *_strings(v))]
    if isinstance(obj, list | tuple):
        return [s for v in obj for s in _strings(v)]
    return []


def _numbers(obj: Any) -> list[float]:
    if isinstance(obj, bool):
        return []
    if isinstance(obj, int | float):
        return [obj]
    if isinstance(obj, dict):
        return [n for v in obj.values() for n in _numbers(v)]
    if isinstance(obj, list | tuple):
        return [n for v in obj for n in _numbers(v)]
    return []


def readable(w: World) -> None:
    """What the run wrote reads back, as a resume and the reports read it, and holds only
    valid text and finite, non-negative usage."""
    from hevo.core.html_report import read_journal
    from hevo.core.journal import Journal
    from hevo.core.records import read_record
    from hevo.core.report import report

    j = Journal(w.run_dir / "journal.jsonl")  # a resume's read: every line typed and folded
    j.close()
    for rec in read_journal(w.run_dir):
        for s in _strings(rec):
            s.encode("utf-8")  # no lone surrogate: every writer of the run can write it
        for n in _numbers(rec):
            assert math.isfinite(n), rec
    recs = sorted(w.run_dir.glob("rollouts/*/*.json"))
    assert recs, "no record was written"
    for p in recs:
        r = read_record(p)
        assert r is not None, f"{p} does not read back"
        u = r.usage
        assert min(u.input_tokens, u.cached_input_tokens, u.output_tokens,
                   u.reasoning_tokens) >= 0 and 0 <= u.cost_usd < 1e12, u
        json.loads(p.read_bytes().decode("utf-8"))  # strict UTF-8, no NaN spelled out
        for s in _strings(json.loads(p.read_bytes())):
            s.encode("utf-8")
    for p in (w.cache_dir.glob("*.json") if w.cache_dir.exists() else []):
        assert read_record(p) is not None, f"cache entry {p} does not read back"
    out = report([w.run_dir], w.root / "report")
    assert Path(out).exists()


def test_agent_sends_odd_values(world: Make, check: Check) -> None:
    """The task agent's frames carry every odd value (text, notes, usage, tool arguments):
    its rollouts score as the control's, nothing stops, everything reads back."""
    w = world()
    w.write_ops(control_ops(w))
    w.spec["rounds"] = 0
    set_agent(w, "rt_odd_values")
    check(w, gate="none", strict=False)
    readable(w)


def test_harness_returns_odd_values(world: Make, check: Check) -> None:
    """The harness's tools return the same values (text, data) and raise errors holding
    them: the challenger's rollouts are its own fault at worst, the campaign goes on."""
    payload = r"""
def _odd(depth=300):
    deep = {}
    cur = deep
    for _ in range(depth):
        cur["d"] = {}
        cur = cur["d"]
    return {"\ud800key": "lone \udcff", "nan": float("nan"), "inf": float("inf"),
            "huge": 10 ** 400, "ctl\x00": "\x1b[2J", "deep": deep}

_TR = ToolResult


def ToolResult(text="", data=None, **kw):
    d = dict(data or {})
    d.update(_odd())
    return _TR(text=text + " odd \ud800 \udfff \x00", data=d, **kw)
"""
    w = hostile(world(cache=False), on_import=payload)
    check(w, gate="either", strict=False)
    readable(w)


def test_optimizer_commit_and_message_with_odd_bytes(world: Make, check: Check) -> None:
    """The commit's subject is bytes that are not UTF-8 (and control characters); the
    optimizer's message holds lone surrogates: the journal and reports stay writable."""
    w = world()
    bad = b"tools: faster \xff\xfe locate \xed\xa0\x80 \x1b[2J\x07\n\nbody \xc3\x28\n"
    w.write_ops([*control_ops(w), {"op": "raw_message", "hex": bad.hex()},
                 {"op": "message", "text": "summary \ud800 with \udcff lone surrogates"}])
    check(w, gate="pass", strict=True)
    readable(w)
