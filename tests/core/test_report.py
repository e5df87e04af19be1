"""``hevo report``: intervals on every rate, early-stopped challengers as ranges."""

from __future__ import annotations

from pathlib import Path

import pytest
from hevo.core.report import markdown, plot, report, summarize
from hevo.core.status import load_status
from hevo.testing import decode_image_size
from test_status import C0, C1, C2, old_round, rollouts, write_run


def _run(tmp_path: Path) -> Path:
    recs = [*rollouts(C0, "1100"),
            {"event": "evaluation_finished", "label": f"train-{C0[:12]}", "successes": 2, "n": 4},
            *rollouts(C1, "1110"), old_round(1, C0, C1, 2, 3, True),
            *rollouts(C2, "00", ["t:2", "t:3"]), old_round(2, C1, C2, 3, 0, False, saved=2),
            {"event": "heldout", "node": "final champion", "commit": C1, "successes": 3, "n": 4},
            {"event": "heldout", "node": "baseline", "commit": C0, "successes": 1, "n": 4}]
    return write_run(tmp_path / "run", recs)


def test_the_table_has_intervals(tmp_path: Path) -> None:
    st = load_status(_run(tmp_path))
    s = summarize(st)
    assert s["train_baseline"]["rate"] == 0.5 and s["train_final"]["successes"] == 3
    assert s["heldout_final"]["lo"] < 0.75 < s["heldout_final"]["hi"]
    md = markdown([st], "training.png")
    assert "50% [15-85] -> 75% [30-95] (R1)" in md  # Wilson 95% of 2/4 and 3/4
    assert "| 25% [5-70] | 75% [30-95] |" in md  # held-out baseline and final champion
    # the early-stopped challenger of round 2: what ran, of what was planned
    assert "0/2 of 4 run (0-66%)" in md
    assert "0-1 of 2: -50 pts [" in md  # paired on the two cases both ran
    assert "held-out final champion" in md and "3/4 (30-95%)" in md


def test_challengers_at_or_below_the_champion_count_ties_and_early_stops(tmp_path: Path
                                                                           ) -> None:
    # the paper's "22 of 30": round 1's 3/4 beat 2/4; round 2's 0 of 2 run is at or below 3/4
    st = load_status(_run(tmp_path))
    s = summarize(st)
    assert (s["challengers_at_or_below"], s["challengers_scored"]) == (1, 2)
    md = markdown([st], "training.png")
    assert md.splitlines()[6].endswith("| 1 of 2 |")
    assert "Over these" not in md  # nothing is pooled for one campaign
    # a tie is at or below: a challenger equal to its champion is not better
    tie = write_run(tmp_path / "tie", [
        *rollouts(C0, "1100"),
        {"event": "evaluation_finished", "label": f"train-{C0[:12]}", "successes": 2, "n": 4},
        *rollouts(C1, "0011"), old_round(1, C0, C1, 2, 2, False)])
    st2 = load_status(tie)
    assert (summarize(st2)["challengers_at_or_below"], summarize(st2)["challengers_scored"]) \
        == (1, 1)
    # an early stop counts by what it settled, never by the rate of what ran
    from hevo.core.stats import at_or_below
    assert at_or_below(69, 76, 100, 93, 100) is True  # at most 93/100 with its 24 unrun
    assert at_or_below(95, 96, 100, 93, 100) is False  # at least 95/100
    assert at_or_below(80, 90, 100, 85, 100) is None  # 80..90 of 100: not settled
    assert at_or_below(3, 4, 4, 3, 4) is True and at_or_below(4, 4, 4, 3, 4) is False
    pooled = markdown([st, st2], "training.png")
    # 2 of 3 pooled, with its Wilson interval
    assert "Over these 2 campaigns, 2 of 3 challengers were at or below the champion they " \
           "met: 67% [21-94]" in pooled


def test_report_writes_the_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _run(tmp_path)
    out = report([run])
    fmt, w, h = decode_image_size((out / "training.png").read_bytes())
    assert fmt == "png" and w > 400 and h > 200
    assert "95% Wilson intervals" in capsys.readouterr().out


def test_the_plot_draws_a_range_not_a_score_for_an_early_stop(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    import matplotlib.axes

    marks: list[tuple[str, object]] = []
    real_bar, real_errorbar = matplotlib.axes.Axes.bar, matplotlib.axes.Axes.errorbar

    def bar(self, x, height, *a, bottom=0, **k):  # type: ignore[no-untyped-def]
        if not isinstance(x, list):
            marks.append(("range", (x, bottom, bottom + height)))
        return real_bar(self, x, height, *a, bottom=bottom, **k)

    def errorbar(self, x, y, *a, **k):  # type: ignore[no-untyped-def]
        marks.append(("score", (tuple(x), tuple(y))))
        return real_errorbar(self, x, y, *a, **k)

    monkeypatch.setattr(matplotlib.axes.Axes, "bar", bar)
    monkeypatch.setattr(matplotlib.axes.Axes, "errorbar", errorbar)
    plot([load_status(_run(tmp_path))], tmp_path / "p.png")
    # round 1 (complete) is a score with its interval; round 2 (0 of 2 run, 2 unrun of 4) is
    # the range 0%..50% of its possible full score, and no score
    assert ("score", ((1,), (75.0,))) in marks
    assert ("range", (2, 0.0, 50.0)) in marks
    assert not [m for m in marks if m[0] == "score" and m[1][0] == (2,)]  # type: ignore[index]
