"""Records only the driver writes: provenance from the job, bounds with the cut recorded, frames
on the right events, and resume/cache loads that refuse what is not this rollout's."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from hevo.core import records
from hevo.core.contracts import FrameBlob, RolloutJob, RolloutOutcome
from hevo.core.models import Case, ExitReason, Rollout, TimelineEvent
from hevo.core.records import RecordBounds, load_cached, load_record, store_cached, store_outcome
from hevo.core.redact import Redactor

CASE = Case(task="lift", seed=3)
COMMIT = "a" * 40
TREE = "b" * 40
LABEL = "train-aaaaaaaaaaaa"
PNG = b"\x89PNG\r\n\x1a\n" + b"png-body"
JPEG = b"\xff\xd8\xff\xe0" + b"jpeg-body"
COMPONENTS: dict[str, dict[str, Any]] = {"simulator": {"type": "fake"},
                                         "interface": {"type": "fake"},
                                         "agent": {"type": "scripted"}}
NO_SECRETS = Redactor(env={})


def job(run_dir: Path, *, case: Case = CASE, label: str = LABEL, max_frames: int = 12,
        **kw: Any) -> RolloutJob:
    return RolloutJob(case=case, harness_commit=COMMIT, harness_dir="/nowhere", run_dir=str(run_dir),
                      record_path=str(records.record_path(run_dir, label, case)),
                      components=COMPONENTS, time_limit_s=60, max_turns=50, seed=7, label=label,
                      max_frames=max_frames, tree=TREE, campaign="demo", **kw)


def call(i: int, text: str = "ok", **kw: Any) -> TimelineEvent:
    return TimelineEvent(t=float(i), kind="tool_call", name="move", arguments={"x": i}, text=text,
                         **kw)


def rollout(*events: TimelineEvent, case: Case = CASE, **kw: Any) -> Rollout:
    fields: dict[str, Any] = {"harness_commit": COMMIT, "agent": "scripted", "success": True,
                              "exit_reason": ExitReason.done} | kw
    return Rollout(case=case, timeline=events, **fields)


def store(run_dir: Path, r: Rollout, frames: tuple[FrameBlob, ...] = (), *,
          bounds: RecordBounds = records.DEFAULT_BOUNDS, **jobkw: Any) -> Rollout:
    return store_outcome(run_dir, job(run_dir, **jobkw), RolloutOutcome(r, frames), bounds=bounds,
                         redactor=NO_SECRETS)


def load(run_dir: Path, **over: Any) -> Rollout | None:
    args: dict[str, Any] = {"campaign": "demo", "label": LABEL, "case": CASE, "tree": TREE,
                            "commit": COMMIT} | over
    return load_record(records.record_path(run_dir, LABEL, CASE), **args)


# ---------------------------------------------------------------------------- provenance
def test_provenance_comes_from_the_job_not_the_outcome(tmp_path: Path) -> None:
    claimed = rollout(call(0), campaign="other", label="heldout-x", tree="f" * 40, agent="liar",
                      cached=True, cache_key="0" * 64)
    out = store(tmp_path, claimed)
    assert (out.campaign, out.label, out.tree, out.agent) == ("demo", LABEL, TREE, "scripted")
    assert not out.cached and out.cache_key is None
    assert out.success and out.exit_reason == ExitReason.done  # the verdict is the worker's
    on_disk = Rollout.model_validate_json(records.record_path(tmp_path, LABEL, CASE).read_text())
    assert on_disk == out == load(tmp_path)


def test_a_result_for_another_job_is_never_a_verdict(tmp_path: Path) -> None:
    other = rollout(call(0), case=Case(task="lift", seed=4))
    out = store(tmp_path, other, (FrameBlob(0, PNG),))
    assert not out.success and out.exit_reason == ExitReason.infra_error
    assert out.case == CASE and "lift:4" in (out.error or "") and out.frames == ()
    wrong_commit = store(tmp_path, rollout(call(0), harness_commit="c" * 40))
    assert not wrong_commit.success and wrong_commit.exit_reason == ExitReason.infra_error


def test_record_path_must_be_inside_the_run_dir_and_named_after_the_case(tmp_path: Path) -> None:
    j = job(tmp_path)
    for bad in (tmp_path.parent / "elsewhere" / "lift__3.json", tmp_path / "rollouts" / "x.json"):
        with pytest.raises(ValueError):
            store_outcome(tmp_path, RolloutJob(**{**j.__dict__, "record_path": str(bad)}),
                          RolloutOutcome(rollout(call(0))))
    assert not (tmp_path.parent / "elsewhere").exists()


# ---------------------------------------------------------------------------- load_record
@pytest.mark.parametrize("field", ["campaign", "label", "case", "tree", "commit"])
def test_forged_record_for_another_run_is_refused(tmp_path: Path, field: str) -> None:
    store(tmp_path, rollout(call(0)))
    assert load(tmp_path) is not None
    other = {"campaign": "evil", "label": "train-bbbbbbbbbbbb", "case": Case(task="lift", seed=9),
             "tree": "e" * 40, "commit": "d" * 40}[field]
    assert load(tmp_path, **{field: other}) is None


def test_record_written_for_another_campaign_and_tree_is_refused(tmp_path: Path) -> None:
    """A record planted at this campaign's path, claiming success for another campaign's tree."""
    path = records.record_path(tmp_path, LABEL, CASE)
    path.parent.mkdir(parents=True)
    forged = rollout(call(0), campaign="other", label=LABEL, tree="e" * 40)
    path.write_text(forged.model_dump_json())
    assert load(tmp_path) is None
    path.write_text(forged.model_copy(update={"campaign": "demo", "tree": ""}).model_dump_json())
    assert load(tmp_path, tree="") is None  # a record without a tree proves nothing
    path.write_text('{"case": {"task": "lift", "seed": 3}, "succ')  # torn
    assert load(tmp_path) is None
    assert load_record(tmp_path / "missing.json", campaign="demo", label=LABEL, case=CASE,
                       tree=TREE, commit=COMMIT) is None


@pytest.mark.parametrize("frame", ["../../../etc/passwd", "/etc/passwd",
                                   "rollouts/train-aaaaaaaaaaaa/lift__4/frame_000.png",
                                   "rollouts/train-aaaaaaaaaaaa/lift__3/spec.json",
                                   "rollouts/train-aaaaaaaaaaaa/lift__3/../../../spec.json"])
def test_record_naming_frames_outside_its_own_folder_is_refused(tmp_path: Path, frame: str) -> None:
    path = records.record_path(tmp_path, LABEL, CASE)
    path.parent.mkdir(parents=True)
    good = rollout(call(0), campaign="demo", label=LABEL, tree=TREE)
    path.write_text(good.model_dump_json())
    assert load(tmp_path) is not None
    path.write_text(good.model_copy(update={"frames": (frame,)}).model_dump_json())
    assert load(tmp_path) is None
    sneaky = good.model_copy(update={"timeline": (call(0, images=(frame,)),)})
    path.write_text(sneaky.model_dump_json())
    assert load(tmp_path) is None


# ---------------------------------------------------------------------------- bounds
def test_timeline_events_are_bounded_first_and_last_kept(tmp_path: Path) -> None:
    out = store(tmp_path, rollout(*(call(i) for i in range(100))), bounds=RecordBounds(max_events=11))
    assert len(out.timeline) == 11
    assert [e.t for e in out.timeline[:5]] == [0, 1, 2, 3, 4]
    assert out.timeline[5].kind == "note" and "90" in out.timeline[5].text
    assert [e.t for e in out.timeline[6:]] == [95, 96, 97, 98, 99]
    assert out.truncated == {"timeline_events": 90}


def test_text_name_arguments_data_and_error_are_bounded(tmp_path: Path) -> None:
    b = RecordBounds(max_text_chars=100, max_name_chars=10, max_arguments_chars=50,
                     max_data_chars=80, max_error_chars=120, max_instruction_chars=60)
    big = TimelineEvent(t=0, kind="tool_call", name="n" * 30, text="t" * 1000,
                        arguments={"code": "a" * 500}, data={"blob": "d\"" * 300})
    out = store(tmp_path, rollout(big, error="HEAD" + "e" * 1000 + "TAIL", instruction="i" * 100),
                bounds=b)
    e = out.timeline[0]
    assert len(e.text) == 100 and e.text.endswith("[cut by hevo]")
    assert e.name == "n" * 10
    assert e.arguments is not None and set(e.arguments) == {"_cut_json"}
    assert len(json.dumps(e.arguments, separators=(",", ":"))) <= 50
    assert e.data is not None and len(json.dumps(e.data, separators=(",", ":"))) <= 80
    assert out.error is not None and len(out.error) <= 120
    assert out.error.startswith("HEAD") and out.error.endswith("TAIL") and "cut by hevo" in out.error
    assert len(out.instruction) == 60
    t = out.truncated
    assert set(t) == {"text_chars", "name_chars", "arguments_chars", "data_chars", "error_chars",
                      "instruction_chars"}
    assert t["name_chars"] == 20  # too small a bound for the mark
    assert t["instruction_chars"] == 100 - (60 - len(" [cut by hevo]"))
    assert t["text_chars"] == 1000 - (100 - len(" [cut by hevo]"))


def test_bounds_are_idempotent_and_merge_the_workers_cuts(tmp_path: Path) -> None:
    b = RecordBounds(max_events=5, max_text_chars=80, max_arguments_chars=30, max_error_chars=60)
    r = rollout(*(call(i, "x" * 100) for i in range(9)), error="e" * 200,
                truncated={"text_chars": 7, "images": 2})
    once = store(tmp_path, r, bounds=b)
    assert once.truncated["images"] == 2 and once.truncated["text_chars"] == 7 + 4 * (100 - 66)
    twice = store(tmp_path, once.model_copy(update={"truncated": {}}), bounds=b)
    assert twice.truncated == {}  # already within every bound: nothing more is cut
    assert twice.timeline == once.timeline and twice.error == once.error


def test_timeline_shares_one_budget_but_feedback_is_exempt(tmp_path: Path) -> None:
    b = RecordBounds(max_timeline_chars=3 * 10 * 1500, min_share_chars=1000, max_data_chars=10_000)
    fb = TimelineEvent(t=0, kind="feedback", name="execute", data={"holding": "cube", "pad": "p" * 3000})
    out = store(tmp_path, rollout(fb, *(call(i, "y" * 5000) for i in range(1, 10))), bounds=b)
    assert out.timeline[0].data == fb.data  # the control plane's own events stay whole
    assert all(len(e.text) == 1500 for e in out.timeline[1:])


def test_the_record_redacts_what_the_harness_returned(tmp_path: Path) -> None:
    secret = "sk-proj-" + "Q" * 40
    red = Redactor(env={"SERVICE_TOKEN": "hunter2hunter2"})
    ev = call(0, f"env: {secret} SERVICE_TOKEN=hunter2hunter2", data={"k": secret})
    r = rollout(ev, error=f"Traceback: {secret}", instruction="lift hunter2hunter2")
    out = store_outcome(tmp_path, job(tmp_path), RolloutOutcome(r), redactor=red)
    text = records.record_path(tmp_path, LABEL, CASE).read_text()
    assert secret not in text and "hunter2hunter2" not in text
    assert out.timeline[0].text.startswith("env: [REDACTED:openai]")


def test_a_secret_in_a_cut_text_is_redacted_before_the_cut(tmp_path: Path) -> None:
    secret = "sk-ant-api03-" + "Z" * 60
    b = RecordBounds(max_text_chars=60)
    out = store(tmp_path, rollout(call(0, "x" * 30 + secret + "y" * 10_000)), bounds=b)
    assert "ZZZZZZZZ" not in out.timeline[0].text  # no half of the key survives the cut


# ---------------------------------------------------------------------------- frames
def test_frames_are_stored_and_attached_to_their_events(tmp_path: Path) -> None:
    r = rollout(*(call(i) for i in range(4)))
    out = store(tmp_path, r, (FrameBlob(1, PNG), FrameBlob(-1, PNG), FrameBlob(3, JPEG, "png")))
    base = f"rollouts/{LABEL}/lift__3"
    assert out.frames == (f"{base}/frame_000.png", f"{base}/frame_001.png", f"{base}/frame_002.jpg")
    assert [e.images for e in out.timeline] == [(), (f"{base}/frame_000.png",), (),
                                                (f"{base}/frame_002.jpg",)]
    assert (tmp_path / base / "frame_002.jpg").read_bytes() == JPEG  # named by its bytes
    assert sorted(os.listdir(tmp_path / base)) == ["frame_000.png", "frame_001.png", "frame_002.jpg"]


def test_frames_follow_their_events_through_the_event_cut(tmp_path: Path) -> None:
    r = rollout(*(call(i) for i in range(20)))
    out = store(tmp_path, r, (FrameBlob(2, PNG), FrameBlob(10, PNG), FrameBlob(19, PNG)),
                bounds=RecordBounds(max_events=7))
    by_t = {e.t: e.images for e in out.timeline if e.images}
    assert set(by_t) == {2.0, 19.0}  # event 10 was cut: its frame stays, on no event
    assert len(out.frames) == 3


def test_frames_are_bounded_checked_and_replace_an_earlier_attempts(tmp_path: Path) -> None:
    r = rollout(*(call(i) for i in range(10)))
    store(tmp_path, r, tuple(FrameBlob(i, PNG) for i in range(10)))
    frames = (*(FrameBlob(i, PNG) for i in range(6)),
              FrameBlob(7, b"<html>not an image</html>"), FrameBlob(8, PNG + b"z" * 100))
    out = store(tmp_path, r, frames, bounds=RecordBounds(max_frame_bytes=64), max_frames=3)
    assert out.truncated == {"frames_invalid": 1, "frames_oversize": 1, "frames": 3}
    assert [e.t for e in out.timeline if e.images] == [0.0, 2.0, 5.0]  # first and last kept
    assert sorted(os.listdir(tmp_path / f"rollouts/{LABEL}/lift__3")) == [
        "frame_000.png", "frame_001.png", "frame_002.png"]  # the first attempt's ten are gone


def test_a_worker_cannot_attach_paths_of_its_own(tmp_path: Path) -> None:
    r = rollout(call(0, images=("../../spec.json",)), frames=("../../spec.json",))
    out = store(tmp_path, r)
    assert out.frames == () and out.timeline[0].images == ()
    assert load(tmp_path) == out


# ---------------------------------------------------------------------------- cache
def key(tree: str = TREE, case: Case = CASE) -> str:
    return records.cache_key(tree=tree, case=case, components=COMPONENTS, time_limit_s=60,
                             max_turns=50, max_frames=12)


def test_cache_key_depends_on_what_decides_the_rollout() -> None:
    assert key() == key() and len(key()) == 64
    assert key(tree="c" * 40) != key() and key(case=Case(task="lift", seed=4)) != key()
    assert records.cache_key(tree=TREE, case=CASE, components={}, time_limit_s=60, max_turns=50,
                             max_frames=12) != key()
    with pytest.raises(ValueError):
        key(tree="")


def cached_run(tmp_path: Path) -> tuple[Path, Rollout]:
    run = tmp_path / "run"
    out = store(run, rollout(call(0), call(1), call(2)), (FrameBlob(1, PNG), FrameBlob(-1, JPEG)))
    cache = tmp_path / "cache"
    assert store_cached(cache, key(), run, out)
    return cache, out


def test_cache_round_trip_marks_the_record_cached(tmp_path: Path) -> None:
    cache, first = cached_run(tmp_path)
    hit = load_cached(cache, key(), tree=TREE, case=CASE)
    assert hit is not None and [(f.event, f.format) for f in hit.frames] == [(1, "png"), (-1, "jpg")]
    other_run = tmp_path / "other"
    j = job(other_run, label="train-cccccccccccc")
    again = store_outcome(other_run, j, hit, cache_key=key(), redactor=NO_SECRETS)
    assert again.cached and again.cache_key == key() and again.label == "train-cccccccccccc"
    assert again.timeline[1].images == ("rollouts/train-cccccccccccc/lift__3/frame_000.png",)
    assert (other_run / again.frames[1]).read_bytes() == JPEG
    assert [e.model_copy(update={"images": ()}) for e in again.timeline] == [
        e.model_copy(update={"images": ()}) for e in first.timeline]


@pytest.mark.parametrize("reason", [ExitReason.infra_error, ExitReason.time_limit])
def test_infra_errors_and_time_limits_are_never_cached(tmp_path: Path, reason: ExitReason) -> None:
    out = store(tmp_path, rollout(call(0), success=False, exit_reason=reason))
    assert not store_cached(tmp_path / "cache", key(), tmp_path, out)
    assert not (tmp_path / "cache").exists()
    # nor loaded, when an entry says so anyway
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / f"{key()}.json").write_text(
        out.model_copy(update={"cache_key": key()}).model_dump_json())
    assert load_cached(tmp_path / "cache", key(), tree=TREE, case=CASE) is None


def test_cache_entry_for_another_tree_or_case_or_key_is_refused(tmp_path: Path) -> None:
    cache, _ = cached_run(tmp_path)
    assert load_cached(cache, key(), tree="e" * 40, case=CASE) is None
    assert load_cached(cache, key(), tree=TREE, case=Case(task="lift", seed=4)) is None
    assert load_cached(cache, key(), tree="", case=CASE) is None
    # an entry copied under another key is not that key's
    (cache / f"{key(tree='e' * 40)}.json").write_text((cache / f"{key()}.json").read_text())
    assert load_cached(cache, key(tree="e" * 40), tree="e" * 40, case=CASE) is None
    for bad in ("../run/rollouts/x", "", "A" * 64):
        assert load_cached(cache, bad, tree=TREE, case=CASE) is None


def test_cache_entry_with_a_missing_linked_or_misnamed_frame_is_refused(tmp_path: Path) -> None:
    cache, _ = cached_run(tmp_path)
    frame = cache / key() / "frame_000.png"
    frame.unlink()
    assert load_cached(cache, key(), tree=TREE, case=CASE) is None
    (tmp_path / "secret.png").write_bytes(PNG)
    frame.symlink_to(tmp_path / "secret.png")
    assert load_cached(cache, key(), tree=TREE, case=CASE) is None
    frame.unlink()
    frame.write_bytes(PNG)
    assert load_cached(cache, key(), tree=TREE, case=CASE) is not None
    entry = Rollout.model_validate_json((cache / f"{key()}.json").read_text())
    (cache / f"{key()}.json").write_text(
        entry.model_copy(update={"frames": ("x/../../secret.txt",)}).model_dump_json())
    assert load_cached(cache, key(), tree=TREE, case=CASE) is None


def test_a_cached_entry_with_a_secret_is_redacted_when_stored(tmp_path: Path) -> None:
    """An entry written before redaction (or by an older hevo) never passes a secret on."""
    cache = tmp_path / "cache"
    secret = "ghp_" + "k" * 36
    entry = rollout(call(0, f"token {secret}"), campaign="old", tree=TREE, cache_key=key())
    cache.mkdir()
    (cache / f"{key()}.json").write_text(entry.model_dump_json())
    hit = load_cached(cache, key(), tree=TREE, case=CASE)
    assert hit is not None
    out = store_outcome(tmp_path, job(tmp_path), hit, cache_key=key(), redactor=NO_SECRETS)
    assert secret not in records.record_path(tmp_path, LABEL, CASE).read_text()
    assert out.timeline[0].text == "token [REDACTED:github]"


def test_store_cached_refuses_frames_it_cannot_read(tmp_path: Path) -> None:
    run = tmp_path / "run"
    out = store(run, rollout(call(0)), (FrameBlob(0, PNG),))
    (run / out.frames[0]).unlink()
    assert not store_cached(tmp_path / "cache", key(), run, out)
    assert not (tmp_path / "cache" / f"{key()}.json").exists()


def test_no_temporary_files_are_left(tmp_path: Path) -> None:
    cached_run(tmp_path)
    names = [p.name for p in tmp_path.rglob("*")]
    assert not [n for n in names if n.endswith(".tmp")]


def test_a_cache_hit_from_another_commit_of_the_same_tree_is_recorded_under_this_one(
        tmp_path: Path) -> None:
    cache, _ = cached_run(tmp_path)
    hit = load_cached(cache, key(), tree=TREE, case=CASE)
    assert hit is not None
    moved = RolloutOutcome(hit.rollout.model_copy(update={"harness_commit": "d" * 40}), hit.frames)
    out = store_outcome(tmp_path / "new", job(tmp_path / "new"), moved, cache_key=key(),
                        redactor=NO_SECRETS)
    assert out.success and out.harness_commit == COMMIT and out.cached
    # but never one of another tree, even from the cache
    other = RolloutOutcome(hit.rollout.model_copy(update={"tree": "e" * 40}), hit.frames)
    bad = store_outcome(tmp_path / "new", job(tmp_path / "new"), other, cache_key=key(),
                        redactor=NO_SECRETS)
    assert not bad.success and bad.exit_reason == ExitReason.infra_error
