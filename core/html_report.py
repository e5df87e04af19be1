"""``hevo report --html`` and the data behind ``hevo serve``: one page a person can look at.

The page (``core/templates/report.{html,css,js}``, inlined into ``index.html``) renders one JSON
model (:func:`build_model`): every run's summary with intervals, its lineage of commits
(baseline, promoted, rejected, gate-rejected attempts), its rounds, the outcome of every rollout
by case, held-out results, cost and rollouts spent. A rollout's details (timeline, frames,
failure signature) and a commit's diff are separate JSONP-style ``.js`` files that the page loads
on demand with a ``<script>`` tag: that works from ``file://`` (where ``fetch`` is blocked) and
over HTTP alike, so the static report and ``hevo serve`` share one page. Frames are shown as JPEG
thumbnails (Pillow, else OpenCV, else the originals) that link to the originals in the run
directory.

Static layout (``OUT`` is ``RUN_DIR/report`` for one run)::

    OUT/index.html                                   the page, data and code inlined
    OUT/data/run<i>/rollouts/<label>/<case>.js       one rollout, on demand
    OUT/data/run<i>/commits/<sha>.js                 one commit's message and diff, on demand
    OUT/thumbs/run<i>/rollouts/<label>/<case>/frame_NNN.jpg

The journal is read defensively: a field an older run lacks is shown as unknown, and fields that
newer runs add (planned and run case counts, intervals, stop reasons) are shown when present.
Everything the optimizer or a task agent wrote (commit messages, diffs, timeline text) is
untrusted: the page puts it in the DOM only as text, and its Content-Security-Policy allows no
network access at all. Secrets are redacted (``core/redact.py``) from everything the page shows.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

from .errors import HevoError
from .events import (
    GateChecked,
    HeldoutResult,
    JournalError,
    ProposalMade,
    RolloutFinished,
    RoundDecided,
    RoundRecord,
    iter_records,
    parse_event,
)
from .models import EvaluationSummary, ExitReason
from .runstate import EvaluationState, RunState
from .runstate import load_run as load_state
from .stats import wilson

#: bumped when the on-demand files change shape: a report written by another version rebuilds
FORMAT = "hevo-report-1"
THUMB_PX = 320
#: bounds of what one rollout or commit file carries (records are bounded too; this is the page's)
TEXT_CHARS = 20_000
DATA_CHARS = 20_000
DIFF_BYTES = 400_000
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".webp", ".gif"}
_SHA = re.compile(r"^[0-9a-f]{7,64}$")
_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_SLUG = re.compile(r"^[A-Za-z0-9_.\-]+$")
_TEMPLATES = files("hevo.core") / "templates"



# --------------------------------------------------------------------------- reading a run


def read_journal(run_dir: Path) -> list[dict[str, Any]]:
    """The journal's whole records as written (dicts), for tools and tests; a line still being
    written (no newline yet) is left out. hevo's own views read the typed
    :class:`~hevo.core.runstate.RunState` instead."""
    try:
        return [r for _, r in iter_records(run_dir / "journal.jsonl")
                if isinstance(r, dict) and isinstance(r.get("event"), str)]
    except (OSError, JournalError):
        return []


def rollout_events(state: RunState) -> dict[tuple[str, str], RolloutFinished]:
    """``(label, case)`` -> the last rollout record of that case."""
    return {(r.label, r.case): r for r in state.of(RolloutFinished)}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def discover_runs(paths: Sequence[Path]) -> list[Path]:
    """Run directories among ``paths``: each is a run directory (it holds ``journal.jsonl``) or
    a sweep directory: the started campaigns its ``sweep.json`` lists (``hevo sweep``), in its
    order, or else the run directories up to three levels down, in name order."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if (p / "journal.jsonl").is_file():
            out.append(p)
            continue
        manifest = _read_json(p / "sweep.json")  # `hevo sweep`: its campaigns, in its order
        listed = [p / str(c.get("results_dir")) for c in _list(_dict(manifest).get("campaigns"))
                  if isinstance(c, dict) and c.get("results_dir")]
        found = [d for d in listed if (d / "journal.jsonl").is_file()] or _runs_below(p)
        if not found:
            raise HevoError(f"{p} is neither a run directory (no journal.jsonl) nor a sweep "
                            "directory (no run directories inside); fix: pass the results_dir "
                            "of a spec you have run")
        out += found
    seen: set[Path] = set()
    uniq = []
    for d in out:
        r = d.resolve()
        if r not in seen:
            seen.add(r)
            uniq.append(d)
    return uniq


def _runs_below(p: Path) -> list[Path]:
    """The run directories up to three levels below ``p``, in name order; never one inside
    another run directory (its exported trees and the optimizer's home are untrusted files: a
    commit carrying a ``journal.jsonl`` is no run) nor behind a link."""
    cands = sorted({j.parent for pat in ("*/journal.jsonl", "*/*/journal.jsonl",
                                         "*/*/*/journal.jsonl") for j in p.glob(pat)})
    out = []
    for d in cands:
        between = [d, *[a for a in d.parents if p in a.parents]]
        if any(a.is_symlink() for a in between) or (d / "journal.jsonl").is_symlink():
            continue
        if any((a / "journal.jsonl").exists() for a in between[1:]):
            continue  # inside a run directory
        out.append(d)
    return out


def slug_of(case: str) -> str:
    """File-name form of a case key, as :attr:`hevo.core.Case.slug` makes it."""
    task, _, seed = case.rpartition(":")
    return f"{task.replace('/', '__')}__{seed}"


def _ci(successes: int, n: int) -> list[float] | None:
    """The Wilson 95 % interval (``core/stats.py``) as the page shows it; None when nothing ran
    (a journal whose counts disagree is clamped, not fatal)."""
    if n <= 0:
        return None
    return [round(v, 4) for v in wilson(min(max(successes, 0), n), n)]


def _dict(x: Any) -> dict[str, Any]:
    return x if isinstance(x, dict) else {}


def _list(x: Any) -> list[Any]:
    return x if isinstance(x, list) else []


def _num(x: Any) -> int | None:
    return int(x) if isinstance(x, int | float) and not isinstance(x, bool) else None


# --------------------------------------------------------------------------- git (read-only)


class GitReader:
    """Plain reads of the harness repository through hevo's one safe git path
    (:func:`~hevo.core.harness.git_run`: hooks, fsmonitor, filters, pagers, external diff and
    attributes off), with no optional locks (reading never writes the repository)."""

    def __init__(self, repo: Path | None) -> None:
        self.repo = repo if repo is not None and repo.is_dir() else None
        if self.repo is not None and self._run("rev-parse", "--git-dir") is None:
            self.repo = None
        self._info: dict[str, dict[str, Any]] = {}
        self._missing: set[str] = set()

    def _run(self, *args: str, stdin: str | None = None) -> str | None:
        if self.repo is None:
            return None
        from .harness import git_run

        try:
            res = git_run(self.repo, *args, check=False, timeout=60,
                          input=None if stdin is None else stdin.encode(),
                          env={"GIT_OPTIONAL_LOCKS": "0"})
        except (OSError, HevoError, subprocess.TimeoutExpired):
            return None
        return res.stdout.decode(errors="replace") if res.returncode == 0 else None

    def commits(self, shas: Iterable[str]) -> dict[str, dict[str, Any]]:
        """``{sha: {parents, time, author, message}}`` for the commits the repository has."""
        want = [s for s in dict.fromkeys(shas) if _SHA.match(s) and s not in self._info
                and s not in self._missing]
        if want:
            check = self._run("cat-file", "--batch-check", stdin="\n".join(want) + "\n") or ""
            have = [ln.split()[0] for ln in check.splitlines() if ln.endswith(" commit")
                    or " commit " in ln]
            self._missing.update(s for s in want if s not in have)
            if have:
                out = self._run("log", "--no-walk=unsorted", "-z", "--no-color",
                                "--format=%H%x1f%P%x1f%at%x1f%an%x1f%B", *have) or ""
                for rec in out.split("\0"):
                    parts = rec.lstrip("\n").split("\x1f", 4)
                    if len(parts) == 5:
                        sha, parents, at, author, msg = parts
                        self._info[sha] = {"parents": parents.split(), "time": int(at or 0),
                                           "author": author, "message": msg.rstrip()}
        return {s: self._info[s] for s in shas if s in self._info}

    def diff(self, parent: str | None, sha: str) -> dict[str, Any]:
        """The change ``parent -> sha`` (``parent`` None: against the empty tree)."""
        base = parent or "4b825dc642cb6eb9a060e54bf8d69288fbee4904"  # git's empty tree
        flags = ("--no-ext-diff", "--no-textconv", "--no-color", "-M")
        stat = self._run("diff", *flags, "--numstat", "-z", base, sha)
        patch = self._run("diff", *flags, base, sha)
        if stat is None or patch is None:
            return {"error": "the harness repository does not have this commit or its parent"}
        files_: list[dict[str, Any]] = []
        parts = stat.split("\0")
        i = 0
        while i < len(parts) and parts[i]:
            fields = parts[i].split("\t")
            if len(fields) == 3 and fields[2] == "" and i + 2 < len(parts):  # a rename: 2 paths
                path = f"{parts[i + 1]} -> {parts[i + 2]}"
                i += 3
            else:
                path = fields[2] if len(fields) > 2 else parts[i]
                i += 1
            files_.append({"path": path, "added": fields[0], "removed": fields[1]})
        raw = patch.encode()
        cut = max(0, len(raw) - DIFF_BYTES)
        return {"parent": parent, "files": files_,
                "diff": raw[:DIFF_BYTES].decode(errors="replace") if cut else patch,
                "diff_cut_bytes": cut}


# --------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class Urls:
    """Where the page finds what it loads on demand: relative to ``index.html`` in a static
    report, server routes under ``hevo serve``."""

    rollout: str  # template with {run} {label} {slug}
    commit: str   # template with {run} {sha}
    frame: Callable[[int, Path, str], str]   # (run index, run dir, frame path in it) -> URL
    thumb: Callable[[int, Path, str], str]


def _eval_view(x: EvaluationState) -> dict[str, Any]:
    """One evaluation as the page shows it: cases planned and run, successes, Wilson interval.

    An ``infra_error`` rollout is no outcome (it says nothing about the harness): it counts in
    ``infra_errors``, not in ``n_run``. The journal's own counts win when it has them."""
    rolls = x.rollouts
    outcomes = [r for r in rolls.values() if r.is_outcome]
    s = sum(1 for r in outcomes if r.success)
    n_run = len(outcomes)
    fin = x.finished
    saved = (fin.saved or 0) if fin is not None else 0
    if fin is not None:
        s, n_run = fin.successes, fin.ran
    planned = x.planned
    n = planned if planned is not None else n_run + saved
    ci: Sequence[float] | None = fin.ci95 if fin is not None else None
    if ci is None:
        ci = _ci(s, n_run)
    stop = fin.stop if fin is not None else None
    return {"label": x.label, "commit": x.commit, "set": x.which, "successes": s,
            "n": n, "n_run": n_run, "ci95": [round(float(c), 4) for c in ci] if ci else None,
            "saved": saved, "finished": fin is not None,
            "stop": stop if stop not in (None, "complete") else None,
            "infra_errors": len(rolls) - len(outcomes),
            "cost_usd": round(sum(float(r.cost_usd or 0) for r in rolls.values()), 6)}


def _result_view(res: EvaluationSummary | None, fallback: dict[str, Any] | None
                 ) -> dict[str, Any] | None:
    """A round's own record of an evaluation (``champion_result``/``challenger_result``: the
    counts its decision used), over the evaluation's journal view."""
    if res is None:
        return fallback
    s, n_run = res.successes or 0, res.n_run
    out = dict(fallback or {})
    out.update({"successes": s, "n_run": n_run, "n": res.n or n_run,
                "ci95": _ci(s, n_run),
                "stop": res.stop if res.stop not in (None, "complete") else None,
                "infra_errors": res.n_infra or out.get("infra_errors", 0)})
    given = res.model_fields_set  # an older journal's summary may lack its label and commit
    out.setdefault("label", res.label if "label" in given else None)
    out.setdefault("commit", res.commit if "commit" in given else None)
    out.setdefault("finished", True)
    out.setdefault("saved", max(0, out["n"] - n_run))
    return out


#: one character per rollout outcome in the case grid
CODES = {"success": "1", "done": "d", "turn_limit": "t", "time_limit": "T", "agent_crash": "c",
         "infra_error": "E", "agent_stopped": "s"}


def _case_order(cases: Iterable[str], tasks: Sequence[str]) -> list[str]:
    rank = {t: i for i, t in enumerate(tasks)}

    def key(c: str) -> tuple[int, str, int]:
        task, _, seed = c.rpartition(":")
        return (rank.get(task, len(rank)), task, int(seed) if seed.isdigit() else 0)

    return sorted(set(cases), key=key)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists, not ours
    return True


def load_run(run_dir: Path, idx: int, urls: Urls, git: GitReader | None = None,
             live_dirs: Sequence[Path] = ()) -> dict[str, Any]:
    """Everything the page shows about one run directory, from its journal's
    :class:`~hevo.core.runstate.RunState`, its spec, records' index and the harness
    repository."""
    state, spec = load_state(run_dir)
    started = state.started
    baseline = (started.baseline or None) if started else None
    evals = state.evaluations
    gates = state.of(GateChecked)
    proposals = state.of(ProposalMade)
    rounds: dict[int, RoundDecided] = {r.round.index: r for r in state.rounds}
    heldout: dict[str, HeldoutResult] = {h.node: h for h in state.heldout if h.commit}
    finished, stopped = state.finished, state.stopped
    views = {k: _eval_view(x) for k, x in evals.items()}

    def view_of(commit: str | None, which: str = "train") -> dict[str, Any] | None:
        return views.get(f"{which}-{commit[:12]}") if commit else None

    # ---- cases and the outcome codes of every evaluation, aligned to them
    tasks = {w: list((spec.get(w) or {}).get("tasks") or []) for w in ("train", "heldout")}
    case_lists: dict[str, list[str]] = {}
    for w in ("train", "heldout"):
        case_lists[w] = _case_order((c for x in evals.values() if x.which == w
                                     for c in x.rollouts), tasks[w])
    codes: dict[str, str] = {}
    for label, x in evals.items():
        cl = case_lists.get(x.which)
        if cl is None:
            continue
        rolls = x.rollouts
        codes[label] = "".join(
            "." if c not in rolls else
            CODES["success"] if rolls[c].success else
            CODES.get(_exit(rolls[c].exit_reason), "0") for c in cl)

    # ---- rounds, including one in progress
    round_list: list[dict[str, Any]] = []
    champion = baseline
    champ_at: dict[int, str | None] = {}
    for t in sorted(rounds):
        r = rounds[t]
        rd = r.round
        dec = rd.decision
        champ = rd.champion or champion
        chall = rd.challenger or None
        champ_at[t] = champ
        promoted = bool(dec and dec.promote) and chall is not None
        round_list.append({
            "index": t, "champion": champ, "challenger": chall, "pending": None,
            "promoted": promoted, "decision": "promoted" if promoted else
            ("gate" if chall is None else "rejected"),
            "reason": dec.reason if dec else "", "statistic": dict(dec.statistic) if dec else {},
            "attempts": rd.attempts, "summary": rd.summary,
            "saved": rd.saved_rollouts,
            "champion_eval": _result_view(rd.champion_result,
                                          view_of(champ) or _fallback_eval(rd, "champion")),
            "challenger_eval": _result_view(rd.challenger_result, view_of(chall) or (
                _fallback_eval(rd, "challenger") if chall else None)),
            "extra_cases": rd.extra_cases,
            "timings": dict(r.timings),
            "extra": {},  # a round record has no field its model does not name
        })
        if promoted:
            champion = chall
    for rs in state.pending_rounds():
        t = rs.index
        passed = rs.passed
        chall = (passed.commit or None) if passed else None
        champ_at[t] = champion
        cv = view_of(chall)
        round_list.append({
            "index": t, "champion": champion, "challenger": chall,
            "pending": "evaluating" if cv else ("gated" if passed else "proposing"),
            "promoted": False, "decision": "pending", "reason": "", "statistic": {},
            "attempts": len(rs.gates),
            "summary": passed.summary if passed else "", "saved": 0,
            "champion_eval": view_of(champion), "challenger_eval": cv, "timings": {},
            "extra_cases": 0, "extra": {}})

    # ---- the lineage: one node per commit (and one per gated attempt that made none)
    nodes: dict[str, dict[str, Any]] = {}
    rank = {"baseline": 5, "promoted": 4, "evaluating": 3, "rejected": 2, "gate": 1}

    def node(key: str, commit: str | None, kind: str, t: int | None) -> dict[str, Any]:
        n = nodes.get(key)
        if n is None:
            n = nodes[key] = {"id": key, "commit": commit, "kind": kind, "rounds": [],
                              "attempts": [], "parent": None, "summary": "", "decision": None}
        elif rank[kind] > rank[n["kind"]]:
            n["kind"] = kind
        if t is not None and t not in n["rounds"]:
            n["rounds"].append(t)
        return n

    if baseline:
        node(baseline, baseline, "baseline", None)["summary"] = "baseline"
    for g in gates:
        t = g.round
        c = g.commit or None
        key = c or f"r{t:03d}-a{g.attempt}"
        n = node(key, c, "gate" if not g.passed else "evaluating", t)
        n["summary"] = n["summary"] or g.summary
        res = g.result
        prop = next((p for p in proposals if p.round == g.round and p.attempt == g.attempt),
                    None)
        n["attempts"].append({
            "round": t, "attempt": g.attempt, "passed": g.passed,
            "failures": list(g.failures), "reasons": list(g.reasons),
            "changed_paths": list(res.changed_paths) if res else [],
            "tests_output": res.tests_output[-TEXT_CHARS:] if res else "",
            "wall_s": res.wall_s if res is not None and "wall_s" in res.model_fields_set
            else None,
            "proposal": prop.message[:TEXT_CHARS] if prop else "",
            "error": prop.error if prop else None})
        if n["parent"] is None:
            n["parent"] = champ_at.get(t, champion)
    for row in round_list:
        c = row["challenger"]
        if c is None:
            continue
        kind = "promoted" if row["promoted"] else ("evaluating" if row["pending"] else "rejected")
        n = node(c, c, kind, row["index"])
        n["summary"] = n["summary"] or row["summary"]
        n["result"] = row["challenger_eval"]  # the counts its decision used
        if n["parent"] is None:
            n["parent"] = row["champion"]
        if not row["pending"]:
            n["decision"] = {"round": row["index"], "promote": row["promoted"],
                             "reason": row["reason"], "statistic": row["statistic"]}
    for n in nodes.values():
        if n["kind"] == "evaluating" and not any(r["challenger"] == n["commit"] and r["pending"]
                                                 for r in round_list):
            n["kind"] = "rejected"  # passed the gate, its round not recorded (an older journal)
    info = (git or GitReader(None)).commits([n["commit"] for n in nodes.values() if n["commit"]])
    for n in nodes.values():
        c = n["commit"]
        meta = info.get(c or "", {})
        parents = meta.get("parents") or []
        if parents and parents[0] in nodes and parents[0] != c:
            n["parent"] = parents[0]  # git's own parent, when it is in the lineage
        if n["kind"] == "baseline" or n["parent"] == n["id"] or n["parent"] not in nodes:
            n["parent"] = None if n["kind"] == "baseline" else (baseline if baseline in nodes
                                                                 and n["id"] != baseline
                                                                 else None)
        n["git_parent"] = parents[0] if parents else None
        n["message"] = meta.get("message") or n["summary"]
        n["subject"] = (n["message"].splitlines() or [""])[0] if n["message"] else ""
        n["time"] = meta.get("time")
        n["author"] = meta.get("author")
        n["train"] = n.pop("result", None) or view_of(c)
        n["heldout"] = [{"node": k, **(view_of(c, "heldout") or {})} for k, h in heldout.items()
                        if h.commit == c]
        n["in_repo"] = bool(meta)

    # ---- held-out, cost, live views
    held = []
    for name, h in heldout.items():
        c = h.commit
        v = view_of(c, "heldout")
        if v is None and h.ran:
            v = {"label": f"heldout-{c[:12]}", "successes": h.successes, "n": h.n,
                 "n_run": h.ran, "ci95": _ci(h.successes, h.ran)}
        held.append({"node": name, "commit": c, **(v or {})})
    done_rolls = state.of(RolloutFinished)
    cost = {
        "agent_usd": round(sum(float(r.cost_usd or 0) for r in done_rolls), 6),
        "optimizer_usd": round(sum(float(p.cost_usd or 0) for p in proposals), 6),
        "agent_tokens": sum(int(r.tokens or 0) for r in done_rolls),
        "optimizer_tokens": sum(p.usage.input_tokens + p.usage.output_tokens
                                for p in proposals),
        "rollouts_run": sum(1 for r in done_rolls if not r.cached),
        "rollouts_cached": sum(1 for r in done_rolls if r.cached),
        "rollouts_saved": sum(v["saved"] for v in views.values()),
        "rollouts_retried": sum(1 for r in done_rolls if r.attempts > 1),
        "infra_errors": sum(1 for r in done_rolls if r.exit_reason == ExitReason.infra_error),
        "rollout_s": round(sum(float(r.wall_s or 0) for r in done_rolls), 1),
        "campaign_s": round(state.last_t - state.first_t, 1) if len(state.events) > 1 else 0.0,
        "proposals": len(proposals), "gate_rejections": sum(1 for g in gates if not g.passed),
    }
    cost["total_usd"] = round(cost["agent_usd"] + cost["optimizer_usd"], 6)
    live = _live_views(live_dirs, evals) if live_dirs else []

    base_view = view_of(baseline)
    champ_view = view_of(champion)
    run_state = ("finished" if finished else f"stopped: {stopped.reason}" if stopped
                 else "in progress" if state.events else "not started")
    return {
        "id": idx, "dir": str(run_dir), "name": spec.get("name") or run_dir.name,
        "selector": (spec.get("selector") or {}).get("type"),
        "agent": (spec.get("agent") or {}).get("type"),
        "optimizer": (spec.get("optimizer") or {}).get("type"),
        "simulator": (spec.get("simulator") or {}).get("type"),
        "b": started.b if started else None,
        "rounds_planned": _num(spec.get("rounds", started.rounds if started else None)),
        "baseline": baseline, "champion": champion, "state": run_state,
        "finished": finished is not None, "harness": started.harness if started else None,
        "harness_found": bool(git and git.repo), "started_t": started.t if started else None,
        "baseline_eval": base_view, "champion_eval": champ_view,
        "cases": {w: [[c, slug_of(c)] for c in cl] for w, cl in case_lists.items()},
        "evals": views, "codes": codes, "rounds": round_list,
        "nodes": sorted(nodes.values(), key=lambda n: (min(n["rounds"] or [0]), n["id"])),
        "heldout": held, "cost": cost, "live": live,
        "urls": {"rollout": urls.rollout.replace("{run}", str(idx)),
                 "commit": urls.commit.replace("{run}", str(idx))},
    }


def _exit(reason: ExitReason | None) -> str:
    return reason.value if reason is not None else ""


def _fallback_eval(rd: RoundRecord, who: str) -> dict[str, Any] | None:
    """A round's own counts when the evaluation's journal records are not there."""
    s = rd.champion_successes if who == "champion" else rd.challenger_successes
    if s is None:
        return None
    return {"successes": s, "n": None, "n_run": None, "ci95": None, "saved": 0,
            "finished": True}


def _live_views(dirs: Sequence[Path], evals: dict[str, EvaluationState]
                ) -> list[dict[str, Any]]:
    """Live views (``core/live.py`` announcements) of rollouts of this run that still run."""
    from .live import read_views

    out = []
    for d in dirs:
        if not d.is_dir():
            continue
        for v in read_views(d):
            x = evals.get(v.label)
            if x is None or x.is_finished or not v.url.startswith(("http://", "https://")):
                continue
            done = x.rollouts.get(v.case)
            if done is not None and float(done.t or 0) >= v.started:
                continue  # that rollout has finished since the view opened
            if not _pid_alive(v.pid):
                continue
            out.append({"url": v.url, "case": v.case, "label": v.label, "pid": v.pid,
                        "started": v.started, "interface": v.interface})
    return out


def build_model(run_dirs: Sequence[Path], urls: Urls, mode: str = "static",
                gits: dict[str, GitReader] | None = None,
                live_dirs: Sequence[Path] = ()) -> dict[str, Any]:
    """The page's whole model for ``run_dirs`` (``gits`` caches repository readers by path)."""
    gits = gits if gits is not None else {}
    runs = []
    for i, d in enumerate(run_dirs):
        key = _repo_key(d)
        if key not in gits:
            gits[key] = GitReader(Path(key) if key else None)
        own = [*live_dirs, d / "live"]
        runs.append(load_run(d, i, urls, gits[key], own))
    return {"format": FORMAT, "mode": mode, "generated": time.strftime("%Y-%m-%d %H:%M:%S"),
            "runs": runs, "signatures": _signature_meanings()}


def _repo_key(run_dir: Path) -> str:
    """The harness repository of a run, as its journal (else its spec) names it; '' if none."""
    try:
        with open(run_dir / "journal.jsonl", "rb") as f:
            first = f.readline()
    except OSError:
        first = b""
    harness: str | None = None
    try:
        started = parse_event(json.loads(first)) if first.endswith(b"\n") else None
    except (ValueError, JournalError):
        started = None
    if started is not None and started.event == "campaign_started":
        harness = started.harness
    spec = _read_json(run_dir / "spec.json") or {}
    return str(harness or (spec.get("harness") or {}).get("repo") or "")


def _signature_meanings() -> dict[str, str]:
    from .evidence import SIGNATURES

    return dict(SIGNATURES)


# --------------------------------------------------------------------------- on-demand files


def _cut(text: str, limit: int) -> tuple[str, int]:
    return (text, 0) if len(text) <= limit else (text[:limit], len(text) - limit)


def _inside(run_dir: Path, rel: str) -> Path | None:
    """``run_dir / rel`` if it is a file inside the run directory (no escape by ``..`` or link)."""
    try:
        root = run_dir.resolve()
        p = (run_dir / rel).resolve()
    except (OSError, ValueError):
        return None
    return p if p.is_relative_to(root) and p.is_file() else None


def record_path(run_dir: Path, label: str, slug: str) -> Path | None:
    """A rollout's record, if there is one (the patterns leave no way out of ``rollouts/``)."""
    if not (_LABEL.match(label) and _SLUG.match(slug)):
        return None
    p = run_dir / "rollouts" / label / f"{slug}.json"
    return p if p.is_file() else None


def rollout_payload(run_dir: Path, idx: int, label: str, slug: str, urls: Urls,
                    journal_event: RolloutFinished | None = None) -> dict[str, Any] | None:
    """One rollout for the page: its record (bounded), signature and frames (thumbnail and
    original URLs), or None when there is no record."""
    path = record_path(run_dir, label, slug)
    raw = _read_json(path) if path else None
    if not isinstance(raw, dict):
        return None
    sigs: list[str] | None = None
    try:
        from .evidence import signatures
        from .models import Rollout

        sigs = signatures(Rollout.model_validate(raw))
    except Exception:
        sigs = None  # a record of another version: shown without a signature
    frames: list[dict[str, Any]] = []
    index: dict[str, int] = {}
    listed: dict[str, set[str]] = {}

    def exists(rel: str) -> bool:
        # the record's own names, checked lexically and against one listing of their folder
        # (a stat per frame is most of the cost at 12 frames x thousands of rollouts)
        parts = rel.split("/")
        if rel.startswith("/") or "\0" in rel or any(x in ("", ".", "..") for x in parts):
            return False
        folder = "/".join(parts[:-1])
        if folder not in listed:
            try:
                listed[folder] = set(os.listdir(run_dir / folder))
            except OSError:
                listed[folder] = set()
        return parts[-1] in listed[folder]

    def frame(rel: Any, event: int | None) -> int | None:
        if not isinstance(rel, str) or os.path.splitext(rel)[1].lower() not in _IMAGE_SUFFIXES:
            return None
        if rel in index:
            if event is not None and frames[index[rel]]["event"] is None:
                frames[index[rel]]["event"] = event
            return index[rel]
        if not exists(rel):
            return None
        index[rel] = len(frames)
        frames.append({"path": rel, "event": event, "thumb": urls.thumb(idx, run_dir, rel),
                       "full": urls.frame(idx, run_dir, rel)})
        return index[rel]

    timeline = []
    cut_text = 0
    events = _list(raw.get("timeline"))
    for i, e in enumerate(events):
        if not isinstance(e, dict):
            continue
        text, c1 = _cut(str(e.get("text") or ""), TEXT_CHARS)
        data = e.get("data")  # controller feedback and tool data: small, bounded by the record
        if isinstance(data, str):
            data, c = _cut(data, DATA_CHARS)
            c1 += c
        cut_text += c1
        imgs = [k for k in (frame(p, i) for p in (e.get("images") or [])) if k is not None]
        timeline.append({"t": e.get("t"), "kind": e.get("kind"), "name": e.get("name"),
                         "arguments": e.get("arguments"), "text": text, "data": data,
                         "is_error": bool(e.get("is_error")), "images": imgs})
    for p in raw.get("frames") or []:
        frame(p, None)
    err, c2 = _cut(str(raw.get("error") or ""), TEXT_CHARS)
    case = _dict(raw.get("case"))
    usage = _dict(raw.get("usage"))
    return {
        "label": label, "slug": slug, "case": f"{case.get('task')}:{case.get('seed')}",
        "harness_commit": raw.get("harness_commit"), "agent": raw.get("agent"),
        "success": bool(raw.get("success")), "exit_reason": raw.get("exit_reason"),
        "signatures": sigs, "wall_s": raw.get("wall_s"), "turns": raw.get("turns"),
        "tool_calls": raw.get("tool_calls"), "attempts": raw.get("attempts"),
        "cached": bool(raw.get("cached")), "instruction": str(raw.get("instruction") or ""),
        "error": err or None, "tokens": int(usage.get("input_tokens") or 0)
        + int(usage.get("output_tokens") or 0),
        "cost_usd": journal_event.cost_usd if journal_event is not None else None,
        "truncated": raw.get("truncated") or {}, "cut_chars": cut_text + c2,
        "timeline": timeline, "frames": frames,
        "final_frame": len(frames) - 1 if frames else None,
    }


def commit_payload(git: GitReader, sha: str, parent: str | None) -> dict[str, Any]:
    meta = git.commits([sha]).get(sha)
    if meta is None:
        return {"sha": sha, "error": "the harness repository is not there or lacks this commit"}
    parents = meta.get("parents") or []
    d = git.diff(parent if parent else (parents[0] if parents else None), sha)
    return {"sha": sha, "message": meta["message"], "author": meta.get("author"),
            "time": meta.get("time"), "parents": parents, **d}


def jsonp(key: str, payload: Any) -> str:
    return f"hevoLoad({json.dumps(key)}, {script_json(payload)});\n"


def script_json(obj: Any) -> str:
    """JSON that is safe inside a ``<script>`` element and as JavaScript source, with secrets
    redacted (everything the page or the server shows passes through here)."""
    from .redact import redact, redact_json

    text = json.dumps(obj, default=str, separators=(",", ":"), ensure_ascii=False)
    clean = redact(text)  # on the text: five times faster than walking the data
    if clean != text:
        try:
            json.loads(clean)
        except ValueError:  # a replacement crossed a string's quotes: redact the data instead
            clean = json.dumps(redact_json(obj), default=str, separators=(",", ":"),
                               ensure_ascii=False)
    return (clean.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
            .replace("\u2028", "\\u2028").replace("\u2029", "\\u2029"))


# --------------------------------------------------------------------------- thumbnails


def _thumbnailer() -> Callable[[Path, int], bytes] | None:
    """JPEG thumbnails with Pillow, else OpenCV; None when neither is installed."""
    try:
        from PIL import Image

        def pil(src: Path, px: int) -> bytes:
            import io

            with Image.open(src) as im:
                im.draft("RGB", (px, px))
                rgb = im.convert("RGB")
                rgb.thumbnail((px, px))
                buf = io.BytesIO()
                rgb.save(buf, "JPEG", quality=78)
                return buf.getvalue()

        return pil
    except ImportError:
        pass
    try:
        import cv2

        def ocv(src: Path, px: int) -> bytes:
            img = cv2.imread(str(src), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"{src}: not a picture")
            h, w = img.shape[:2]
            s = min(1.0, px / max(h, w))
            if s < 1:
                img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))),
                                 interpolation=cv2.INTER_AREA)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 78])
            if not ok:
                raise ValueError(f"{src}: could not encode a thumbnail")
            return bytes(buf)

        return ocv
    except ImportError:
        return None


# --------------------------------------------------------------------------- the page


def render_page(model: dict[str, Any], title: str = "hevo report") -> str:
    """``index.html``: the template with its style, code and ``model`` inlined."""
    html = (_TEMPLATES / "report.html").read_text()
    css = (_TEMPLATES / "report.css").read_text()
    js = (_TEMPLATES / "report.js").read_text()
    from html import escape

    return (html.replace("{{TITLE}}", escape(title))
            .replace("{{CSS}}", css)
            .replace("{{DATA}}", script_json(model))
            .replace("{{JS}}", js.replace("</", "<\\/")))


def _static_urls(out: Path, thumbs: bool) -> Urls:
    out_abs = out.resolve()
    prefix: dict[Path, str] = {}

    def frame(i: int, run_dir: Path, rel: str) -> str:
        if run_dir not in prefix:
            prefix[run_dir] = Path(os.path.relpath(run_dir.resolve(), out_abs)).as_posix()
        return f"{prefix[run_dir]}/{rel}"

    def thumb(i: int, run_dir: Path, rel: str) -> str:
        if not thumbs:
            return frame(i, run_dir, rel)
        return f"thumbs/run{i}/{Path(rel).with_suffix('.jpg').as_posix()}"

    return Urls(rollout="data/run{run}/rollouts/{label}/{slug}.js",
                commit="data/run{run}/commits/{sha}.js", frame=frame, thumb=thumb)


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_html_report(paths: Sequence[Path], out: Path | None = None) -> dict[str, Any]:
    """Write the static page for run or sweep directories ``paths`` into ``out``.

    Incremental: a rollout's file is rewritten only when its record is newer, and written only
    after its thumbnails (so an interrupted write is finished by the next). Returns
    ``{"path", "runs", "rollouts", "thumbs", "seconds"}``."""
    t0 = time.monotonic()
    runs = discover_runs(paths)
    if out is None:
        out = runs[0] / "report" if len(runs) == 1 else Path("report")
    out.mkdir(parents=True, exist_ok=True)
    make = _thumbnailer()
    stamp = out / "data" / "FORMAT"
    fresh = (not stamp.is_file() or stamp.read_text().strip() != FORMAT
             or (make is not None and not (out / "thumbs").is_dir()))
    urls = _static_urls(out, make is not None)
    gits: dict[str, GitReader] = {}
    model = build_model(runs, urls, "static", gits)
    todo: list[tuple[Path, str, list[tuple[Path, Path]]]] = []
    n_rollouts = made = 0

    def flush() -> None:
        nonlocal made
        if make is not None:
            made += _make_thumbs([j for _, _, jobs in todo for j in jobs], make)
        for dst, text, _ in todo:
            _write(dst, text)
        todo.clear()

    for i, (run_dir, run) in enumerate(zip(runs, model["runs"], strict=True)):
        events = rollout_events(RunState.load(run_dir))
        for (label, case), ev in sorted(events.items(), key=lambda kv: str(kv[0])):
            if label not in run["evals"]:
                continue
            slug = slug_of(str(case))
            rec = record_path(run_dir, label, slug)
            if rec is None:
                continue
            n_rollouts += 1
            dst = out / "data" / f"run{i}" / "rollouts" / label / f"{slug}.js"
            if not fresh and dst.exists() and dst.stat().st_mtime >= rec.stat().st_mtime:
                continue
            p = rollout_payload(run_dir, i, label, slug, urls, ev)
            if p is None:
                continue
            jobs = [(run_dir / f["path"], out / f["thumb"]) for f in p["frames"]]
            todo.append((dst, jsonp(f"rollout:{i}:{label}:{slug}", p), jobs))
            if len(todo) >= 200:
                flush()
        git = gits[_repo_key(run_dir)]
        for n in run["nodes"]:
            c = n["commit"]
            if not c or not _SHA.match(c):
                continue
            dst = out / "data" / f"run{i}" / "commits" / f"{c}.js"
            if fresh or not dst.exists():
                _write(dst, jsonp(f"commit:{i}:{c}", commit_payload(git, c, n["git_parent"])))
    flush()
    (out / "index.html").write_text(render_page(model))
    _write(stamp, FORMAT + "\n")
    return {"path": out / "index.html", "runs": len(runs), "rollouts": n_rollouts,
            "thumbs": made, "seconds": round(time.monotonic() - t0, 2)}


def _make_thumbs(jobs: list[tuple[Path, Path]], make: Callable[[Path, int], bytes]) -> int:
    todo = [(s, d) for s, d in jobs if not d.exists() or d.stat().st_mtime < s.stat().st_mtime]
    if not todo:
        return 0

    def one(job: tuple[Path, Path]) -> int:
        src, dst = job
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            data = make(src, THUMB_PX)
        except Exception:
            data = src.read_bytes()  # not decodable here: the browser may still show it
        tmp = dst.with_name(f".{dst.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, dst)
        return 1

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
        return sum(pool.map(one, todo))


def print_summary(result: dict[str, Any]) -> None:
    from rich.console import Console

    c = Console(highlight=False, soft_wrap=True)
    c.print(f"wrote {result['path']} ({result['runs']} run(s), {result['rollouts']} rollouts, "
            f"{result['thumbs']} new thumbnails, {result['seconds']} s); open it in a browser "
            "(works offline, from file://)")

