"""The journal survives a crash mid-write; atomic files are all-or-nothing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hevo.core.events import JournalError
from hevo.core.journal import Journal, atomic_write

C0 = "0" * 40


def rollout(case: str = "lift:0", success: bool = True) -> dict[str, object]:
    """A rollout event's fields, as the campaign writes them."""
    return {"label": "train-000000000000", "case": case, "success": success,
            "exit_reason": "done", "attempts": 1, "cached": False, "cache_key": None,
            "wall_s": 1.5, "cost_usd": 0.0, "tokens": 0}


def stopped(reason: str) -> dict[str, object]:
    return {"reason": reason}


def test_append_and_reload(tmp_path: Path) -> None:
    path = tmp_path / "j" / "journal.jsonl"  # the folder is made
    j = Journal(path)
    a = j.append("rollout", **rollout())
    j.append("stopped", reason="budget")
    j.close()
    assert a["seq"] == 0 and a["event"] == "rollout" and isinstance(a["t"], float)
    again = Journal(path)
    assert [r["seq"] for r in again.records] == [0, 1]
    assert again.events("rollout") == [a]
    assert again.last("stopped") == again.records[1] and again.last("nothing") is None
    again.append("stopped", reason="again", infra=True)
    again.close()
    lines = path.read_text().splitlines()
    assert [json.loads(x)["seq"] for x in lines] == [0, 1, 2]
    assert all(" " not in x.split('"t":')[0] for x in lines)  # compact, one line each


def test_non_json_values_are_stringified(tmp_path: Path) -> None:
    j = Journal(tmp_path / "journal.jsonl")
    j.append("campaign_started", baseline=C0, harness=tmp_path, ref="main", rounds=1, b=2)
    j.close()
    assert Journal(tmp_path / "journal.jsonl").records[0]["harness"] == str(tmp_path)


@pytest.mark.parametrize("tail", [
    b'{"seq":2,"t":1.0,"event":"rol',            # cut mid-record
    b'{"seq":2,"t":1.0,"event":"rol\n',          # cut, then a newline
    b'\x00\x00\x00',                             # garbage from a crash
])
def test_torn_last_line_is_repaired(tmp_path: Path, tail: bytes) -> None:
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    j.append("stopped", **stopped("a"))
    j.append("stopped", **stopped("b"))
    j.close()
    good = path.read_bytes()
    with open(path, "ab") as f:
        f.write(tail)
    j = Journal(path)
    assert [r["reason"] for r in j.records] == ["a", "b"]
    assert path.read_bytes() == good  # cut back to whole records, on disk too
    j.append("stopped", **stopped("c"))
    j.close()
    assert [json.loads(x)["reason"] for x in path.read_text().splitlines()] == ["a", "b", "c"]
    assert [r["seq"] for r in Journal(path).records] == [0, 1, 2]


def test_empty_journal(tmp_path: Path) -> None:
    path = tmp_path / "journal.jsonl"
    path.write_bytes(b"")
    assert Journal(path).records == []


def test_atomic_write(tmp_path: Path) -> None:
    p = tmp_path / "deep" / "file.json"
    atomic_write(p, "one")
    assert p.read_text() == "one"
    atomic_write(p, "two")
    assert p.read_text() == "two"
    assert sorted(os.listdir(p.parent)) == ["file.json"]  # no temporary file left behind


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    p = tmp_path / "file.json"
    atomic_write(p, "old")

    def boom(fd: int) -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="disk gone"):
        atomic_write(p, "new")
    assert p.read_text() == "old"


def test_secrets_never_reach_the_journal(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HEVO_TEST_DEPLOY_TOKEN", "v3ry-s3cret-deploy-value")
    key = "sk-proj-" + "Ab1" * 16
    j = Journal(tmp_path / "journal.jsonl")
    rec = j.append("gate", round=1, attempt=1, commit=None, passed=False,
                   failures=["tests_failed"], summary=f"{tmp_path}",
                   reasons=[f"tests failed: KeyError {key}", "env: HEVO_TEST_DEPLOY_TOKEN="
                            "v3ry-s3cret-deploy-value"],
                   result={"passed": False, "tests_output": f"printed {key}"})
    j.close()
    text = (tmp_path / "journal.jsonl").read_text()
    assert key not in text and "v3ry-s3cret-deploy-value" not in text
    assert rec["reasons"][0] == "tests failed: KeyError [REDACTED:openai]"
    assert "[REDACTED:env:HEVO_TEST_DEPLOY_TOKEN]" in rec["reasons"][1]
    # what append returns is what a reload reads
    assert Journal(tmp_path / "journal.jsonl").records == [rec]


# --------------------------------------------------------------------------- typed events


@pytest.mark.parametrize(("event", "fields", "says"), [
    ("nope", {}, "unknown event 'nope'; known events: campaign_finished"),
    ("rollout", {**rollout(), "sucess": True}, "event 'rollout': unknown field 'sucess'"),
    ("rollout", {k: v for k, v in rollout().items() if k != "tokens"},
     "event 'rollout': missing field(s) tokens"),
    ("rollout", {**rollout(), "attempts": "twice"}, "event 'rollout': field 'attempts': "),
    ("gate", {"round": 1, "attempt": 1, "commit": None, "passed": False,
              "failures": ["bogus"], "reasons": [], "summary": "", "result": {"passed": False}},
     "event 'gate': field 'failures.0': Input should be 'no_commit'"),
    ("round", {"round": {"index": 1, "champion": C0, "typo": 1}, "timings": {}},
     "event 'round': unknown field 'round.typo'"),
])
def test_append_refuses_what_its_model_does_not_say(tmp_path: Path, event: str,
                                                    fields: dict[str, object], says: str
                                                    ) -> None:
    """Nothing a reader would refuse is written: the error names the event and the field, and
    the journal is left as it was."""
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    j.append("stopped", reason="first")
    with pytest.raises(JournalError, match="^journal append: " + _re(says)):
        j.append(event, **fields)
    j.close()
    assert len(path.read_text().splitlines()) == 1 and len(j.records) == 1
    assert len(j.state.events) == 1


def _re(text: str) -> str:
    import re

    return re.escape(text)


def test_optional_fields_may_be_left_out(tmp_path: Path) -> None:
    j = Journal(tmp_path / "journal.jsonl")
    j.append("stopped", reason="budget")  # `infra` is optional
    j.append("stopped", reason="infra", infra=True)
    j.close()
    from hevo.core.events import Stopped

    assert [s.infra for s in Journal(tmp_path / "journal.jsonl").state.of(Stopped)] == \
        [False, True]


def test_the_state_follows_every_append(tmp_path: Path) -> None:
    j = Journal(tmp_path / "journal.jsonl")
    j.append("campaign_started", baseline=C0, harness="/h", ref="main", rounds=1, b=2)
    j.append("rollout", **rollout("lift:0", True))
    j.append("rollout", **{**rollout("lift:1", False), "cost_usd": 0.25})
    st = j.state
    assert st.baseline == C0 and st.b == 2
    assert st.evaluation("train-000000000000").outcomes() == {"lift:0": True, "lift:1": False}
    assert st.has_rollout("train-000000000000", "lift:1") and st.spent_usd == 0.25
    assert st.mean_rollout_usd == 0.125 and not st.has_rollout("train-000000000000", "lift:2")
    j.close()
    again = Journal(tmp_path / "journal.jsonl").state
    assert again.events == st.events


def test_an_unknown_event_in_the_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    j.append("stopped", reason="x")
    j.close()
    with open(path, "a") as f:
        f.write(json.dumps({"seq": 1, "t": 1.0, "event": "teleported", "where": "mars"}) + "\n")
    with pytest.raises(JournalError, match=r"journal.jsonl:2: unknown event 'teleported'"):
        Journal(path)


def test_a_damaged_line_before_others_is_an_error_not_a_cut(tmp_path: Path) -> None:
    """Only the tail can be torn; a bad line with records after it is damage, never cut."""
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    j.append("stopped", reason="a")
    j.append("stopped", reason="b")
    j.close()
    lines = path.read_bytes().split(b"\n")
    path.write_bytes(lines[0] + b"\n" + b'{"seq":1,"ev' + b"\n" + lines[1] + b"\n")
    before = path.read_bytes()
    with pytest.raises(JournalError, match=r"journal.jsonl:2: not a JSON record"):
        Journal(path)
    assert path.read_bytes() == before


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    from hevo.core.events import SCHEMA_VERSION

    (tmp_path / "spec.json").write_text(json.dumps({"name": "x",
                                                    "schema_version": SCHEMA_VERSION + 1}))
    with pytest.raises(JournalError, match=r"written by a newer hevo \(run directory schema "
                       rf"{SCHEMA_VERSION + 1}; this hevo reads up to {SCHEMA_VERSION}\)"):
        Journal(tmp_path / "journal.jsonl")
    assert not (tmp_path / "journal.jsonl").exists()
