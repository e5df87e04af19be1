"""The journal survives a crash mid-write; atomic files are all-or-nothing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hevo.core.journal import Journal, atomic_write


def test_append_and_reload(tmp_path: Path) -> None:
    path = tmp_path / "j" / "journal.jsonl"  # the folder is made
    j = Journal(path)
    a = j.append("rollout", label="x", case="lift:0", success=True)
    j.append("round", round={"index": 1})
    j.close()
    assert a["seq"] == 0 and a["event"] == "rollout" and isinstance(a["t"], float)
    again = Journal(path)
    assert [r["seq"] for r in again.records] == [0, 1]
    assert again.events("rollout") == [a]
    assert again.last("round") == again.records[1] and again.last("nothing") is None
    again.append("more")
    again.close()
    lines = path.read_text().splitlines()
    assert [json.loads(x)["seq"] for x in lines] == [0, 1, 2]
    assert all(" " not in x.split('"t":')[0] for x in lines)  # compact, one line each


def test_non_json_values_are_stringified(tmp_path: Path) -> None:
    j = Journal(tmp_path / "journal.jsonl")
    j.append("x", path=tmp_path)
    j.close()
    assert Journal(tmp_path / "journal.jsonl").records[0]["path"] == str(tmp_path)


@pytest.mark.parametrize("tail", [
    b'{"seq":2,"t":1.0,"event":"rol',            # cut mid-record
    b'{"seq":2,"t":1.0,"event":"rol\n',          # cut, then a newline
    b'\x00\x00\x00',                             # garbage from a crash
])
def test_torn_last_line_is_repaired(tmp_path: Path, tail: bytes) -> None:
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    j.append("a")
    j.append("b")
    j.close()
    good = path.read_bytes()
    with open(path, "ab") as f:
        f.write(tail)
    j = Journal(path)
    assert [r["event"] for r in j.records] == ["a", "b"]
    assert path.read_bytes() == good  # cut back to whole records, on disk too
    j.append("c")
    j.close()
    assert [json.loads(x)["event"] for x in path.read_text().splitlines()] == ["a", "b", "c"]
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
    rec = j.append("gate", passed=False,
                   reasons=[f"tests failed: KeyError {key}", "env: HEVO_TEST_DEPLOY_TOKEN="
                            "v3ry-s3cret-deploy-value"],
                   detail={"output": ("printed", key)}, path=tmp_path)
    j.close()
    text = (tmp_path / "journal.jsonl").read_text()
    assert key not in text and "v3ry-s3cret-deploy-value" not in text
    assert rec["reasons"][0] == "tests failed: KeyError [REDACTED:openai]"
    assert "[REDACTED:env:HEVO_TEST_DEPLOY_TOKEN]" in rec["reasons"][1]
    # what append returns is what a reload reads
    assert Journal(tmp_path / "journal.jsonl").records == [rec]
