"""``hevo sweep``: a study as independent campaigns; ``hevo report SWEEP_DIR``: its aggregates.

A sweep is the cross product of ``--set KEY=V1,V2`` axes times ``--repeats`` seeds of one spec.
Each of its campaigns is an ordinary ``hevo run SPEC --set ...`` in its own process, with its own
results directory under the sweep directory, its own name (so its own harness branch and refs)
and its own seed (the spec's seed plus the repeat index). ``SWEEP_DIR/sweep.json`` lists them
with the exact command of each, written before any starts. Running the same sweep again resumes
every campaign that has not finished (each from its own journal, as ``hevo run`` does) and leaves
finished ones alone. A killed sweep kills its campaigns with it (``PR_SET_PDEATHSIG``).

``--executor ray`` gives every campaign the same Ray cluster: a local one that the sweep starts
(through the ``ray`` executor plugin, which also cleans up after a ``kill -9``) or the one at
``--ray-address``. The executor is no part of a campaign's identity, so a sweep started locally
may resume on Ray.

The report reads only the campaigns' journals, through :func:`read_campaign` and each one's
:class:`~hevo.core.runstate.RunState`, which reads old and new journal fields (``n_run``,
``ci95``, ``champion_result``... where they exist).
Intervals over repeats are Student-t 95% intervals of the mean (none for a single repeat).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml

from .errors import HevoError, ResumeError, SpecError
from .events import (
    HeldoutResult,
    JournalError,
    RolloutFinished,
    RoundDecided,
    parse_event,
    read_spec,
)
from .journal import atomic_write
from .runstate import RunState, label_of, load_run
from .stats import at_or_below

MANIFEST = "sweep.json"
MANIFEST_VERSION = 1

#: the per-campaign numbers the report aggregates over repeats, and how it names them
METRICS = {
    "final_train": "final training success",
    "final_heldout": "final held-out success",
    "node_mean": "held-out node mean",
    "promotions": "promotions",
    "rollouts_run": "rollouts spent",
}
RATES = ("final_train", "final_heldout", "node_mean")
RATE, COUNT = (0.0, 1.0), (0.0, math.inf)
INTERVAL = ("Student-t 95% interval of the mean over repeats, clipped to the possible range "
            "(none for one repeat)")


# --------------------------------------------------------------------------- the plan


def split_values(text: str) -> list[str]:
    """``v1,v2`` -> ``["v1", "v2"]``; commas inside ``[]``, ``{}`` or quotes do not split."""
    out: list[str] = []
    depth, quote, cur = 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return [v.strip() for v in out]


def parse_axes(sets: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["B=5,20", "selector.type=a,b"]`` -> ``[("B", ["5", "20"]), ("selector.type", [...])]``."""
    axes: list[tuple[str, list[str]]] = []
    problems = []
    for item in sets:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            problems.append(f"--set {item!r}: not KEY=V1,V2,...; fix: e.g. --set B=5,20")
            continue
        if any(k == key for k, _ in axes):
            problems.append(f"{key}: set twice; fix: list all its values in one --set {key}=V1,V2")
            continue
        values = split_values(text)
        if len(set(values)) != len(values):
            problems.append(f"{key}: a value is listed twice in {text!r}")
        axes.append((key, values))
    if problems:
        raise SpecError(problems)
    return axes


@dataclass
class Planned:
    """One campaign of a sweep."""

    name: str
    cell: dict[str, Any]          # axis key -> parsed value
    cell_sets: list[str]          # the --set items of its cell
    repeat: int
    seed: int
    results_dir: Path
    sets: list[str] = field(default_factory=list)  # every --set its `hevo run` gets

    def command(self, spec: Path) -> list[str]:
        out = ["hevo", "run", str(spec)]
        for s in self.sets:
            out += ["--set", s]
        return out


def _cell_dir(suffix: str) -> str:
    if not suffix:
        return "base"
    return suffix if len(suffix) <= 120 else hashlib.sha256(suffix.encode()).hexdigest()[:10]


def plan(spec_path: Path, axes: list[tuple[str, list[str]]], repeats: int,
         sweep_dir: Path) -> list[Planned]:
    """The campaigns of a sweep, in a fixed order (cells in the axes' order, then repeats)."""
    from .spec import apply_overrides

    raw = yaml.safe_load(spec_path.read_text())
    if not isinstance(raw, dict) or not isinstance(raw.get("name"), str):
        raise SpecError(["(top level): a spec is a mapping with a name"], str(spec_path))
    base_seed = raw.get("seed", 0)
    if not isinstance(base_seed, int) or isinstance(base_seed, bool):
        raise SpecError([f"seed: expected a whole number, not {base_seed!r}"], str(spec_path))
    out: list[Planned] = []
    keys = [k for k, _ in axes]
    for combo in itertools.product(*(vals for _, vals in axes)):
        cell_sets = [f"{k}={v}" for k, v in zip(keys, combo, strict=True)]
        try:
            cell_raw, suffix = apply_overrides(raw, cell_sets)
        except SpecError as e:
            raise SpecError(e.problems, f"{spec_path} with --set {' '.join(cell_sets)}") from None
        cell = {k: yaml.safe_load(v) if v else None for k, v in zip(keys, combo, strict=True)}
        for k in range(repeats):
            name = f"{cell_raw['name']}--r{k}"
            if len(name) > 64:
                name = (f"{raw['name'][:40]}--"
                        f"{hashlib.sha256(suffix.encode()).hexdigest()[:10]}--r{k}")
            rdir = (sweep_dir / _cell_dir(suffix) / f"r{k}").resolve()
            p = Planned(name=name, cell=cell, cell_sets=cell_sets, repeat=k, seed=base_seed + k,
                        results_dir=rdir)
            p.sets = [*cell_sets, f"seed={p.seed}", f"name={json.dumps(name)}",
                      f"results_dir={json.dumps(str(rdir))}"]
            out.append(p)
    return out


def default_sweep_dir(spec_path: Path) -> Path:
    """``<the spec's results_dir>--sweep``, next to where its single campaign would live."""
    raw = yaml.safe_load(spec_path.read_text())
    rd = raw.get("results_dir") if isinstance(raw, dict) else None
    if not isinstance(rd, str):
        raise SpecError(["results_dir: missing; fix: add it, or give --out"], str(spec_path))
    p = (spec_path.resolve().parent / rd).resolve()
    return p.with_name(p.name + "--sweep")


# --------------------------------------------------------------------------- the manifest


def _manifest(sweep_dir: Path, spec_path: Path, axes: list[tuple[str, list[str]]],
              planned: list[Planned]) -> dict[str, Any]:
    """The manifest after this run: the campaigns already listed, then the new ones."""
    path = sweep_dir / MANIFEST
    old: dict[str, Any] = {}
    if path.exists():
        old = json.loads(path.read_text())
        if Path(old.get("spec", "")) != spec_path.resolve():
            raise ResumeError(f"{sweep_dir} holds a sweep of {old.get('spec')}, not of "
                              f"{spec_path.resolve()}; fix: give another --out")
    campaigns = {c["name"]: c for c in old.get("campaigns", [])}
    for p in planned:
        entry = {"name": p.name, "cell": p.cell, "cell_sets": p.cell_sets, "repeat": p.repeat,
                 "seed": p.seed, "results_dir": os.path.relpath(p.results_dir, sweep_dir),
                 "command": shlex.join(p.command(spec_path.resolve()))}
        prev = campaigns.get(p.name)
        if prev is not None and (prev["results_dir"], prev["seed"]) != (entry["results_dir"],
                                                                          entry["seed"]):
            raise ResumeError(f"{sweep_dir}: campaign {p.name} is listed with results_dir "
                              f"{prev['results_dir']} and seed {prev['seed']}, this sweep "
                              f"would give it {entry['results_dir']} and seed {entry['seed']} "
                              "(the spec's seed changed?); fix: restore it, or give another --out")
        campaigns[p.name] = entry
    axes_out = {a["key"]: a["values"] for a in old.get("axes", [])}
    for k, vals in axes:
        have = axes_out.setdefault(k, [])
        have += [yaml.safe_load(v) if v else None for v in vals
                 if (yaml.safe_load(v) if v else None) not in have]
    return {"version": MANIFEST_VERSION, "spec": str(spec_path.resolve()),
            "axes": [{"key": k, "values": v} for k, v in axes_out.items()],
            "repeats": max([old.get("repeats", 0), *(p.repeat + 1 for p in planned)]),
            "campaigns": list(campaigns.values())}


def load_manifest(sweep_dir: Path) -> dict[str, Any]:
    path = sweep_dir / MANIFEST
    if not path.is_file():
        raise HevoError(f"{sweep_dir} is not a sweep directory (no {MANIFEST}); fix: pass the "
                        "--out of a `hevo sweep`, or its default SPEC's results_dir--sweep")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


# --------------------------------------------------------------------------- running


def _finished(run_dir: Path) -> bool:
    return (run_dir / "journal.jsonl").is_file() and RunState.load(run_dir).is_finished


def _die_with_parent() -> None:  # pragma: no cover - runs in the child
    """In a campaign's process, before exec: die when the sweep does (kill -9 included)."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG


@dataclass
class _Running:
    planned: Planned
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    offset: int = 0
    rounds: int = 0


class Sweep:
    """Runs (or resumes) the campaigns of one sweep. Created by ``hevo sweep``."""

    def __init__(self, spec_path: Path, sets: Sequence[str], repeats: int,
                 sweep_dir: Path | None = None, parallel: int = 1, executor: str | None = None,
                 ray_address: str | None = None, ray_cpus: int | None = None,
                 say: Callable[[str], None] = print) -> None:
        if repeats < 1:
            raise HevoError("--repeats must be at least 1")
        if parallel < 1:
            raise HevoError("--parallel must be at least 1")
        if executor not in (None, "ray"):
            raise HevoError(f"--executor {executor!r}: only 'ray' shares one cluster between "
                            "campaigns; without --executor each campaign uses its spec's executor")
        self.spec_path = spec_path
        self.axes = parse_axes(sets)
        self.repeats = repeats
        self.dir = (sweep_dir or default_sweep_dir(spec_path)).resolve()
        self.parallel = parallel
        self.executor = executor
        self.ray_address = ray_address
        self.ray_cpus = ray_cpus
        self.say = say
        self.planned = plan(spec_path, self.axes, repeats, self.dir)

    # ------------------------------------------------------------------ checks
    def check(self) -> None:
        """Validate every campaign's spec and that an existing run of it is the same campaign;
        create shared harness repositories (before campaigns could race to create them)."""
        from .campaign import MUTABLE_FIELDS
        from .harness import init_harness
        from .plugins import registry
        from .redact import redact_json
        from .spec import dump_resolved, load_spec

        reg = registry()
        problems: list[str] = []
        repos: dict[Path, str | None] = {}
        for p in self.planned:
            try:
                spec = load_spec(self.spec_path, registry=reg, overrides=p.sets)
            except SpecError as e:
                raise SpecError(e.problems, f"{self.spec_path} (campaign {p.name}, --set "
                                f"{' '.join(p.cell_sets)})") from None
            repos[spec.harness.repo] = spec.harness.init_from
            stored = p.results_dir / "spec.json"
            if stored.exists():
                old = redact_json(read_spec(p.results_dir))  # its schema version checked
                new = redact_json(dump_resolved(spec))
                diff = sorted(k for k in set(old) | set(new)
                              if k not in MUTABLE_FIELDS and old.get(k) != new.get(k))
                if diff:
                    problems.append(f"{p.name}: {p.results_dir} holds a run of a different spec "
                                    f"(differs in: {', '.join(diff)})")
        if problems:
            raise ResumeError("this sweep cannot resume:\n" + "\n".join(
                f"  - {x}" for x in problems[:20]) + "\nfix: restore the spec, or give another "
                "--out for a new sweep")
        for repo, init_from in repos.items():
            if not repo.exists() and init_from is not None:
                init_harness(repo, init_from)

    # ------------------------------------------------------------------ the loop
    def run(self) -> int:
        """Run every unfinished campaign; returns the number that did not finish."""
        manifest = _manifest(self.dir, self.spec_path, self.axes, self.planned)
        self.check()
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write(self.dir / MANIFEST, json.dumps(manifest, indent=2))
        # one repeat of every cell before the next repeat: a sweep stopped early still covers
        # the whole design
        todo = sorted((p for p in self.planned if not _finished(p.results_dir)),
                      key=lambda p: p.repeat)
        total = len(self.planned)
        self.say(f"sweep {self.dir}: {total} campaigns ({len(self.planned) // self.repeats} "
                 f"cells x {self.repeats} repeats), {total - len(todo)} finished, "
                 f"{len(todo)} to run, {self.parallel} at a time")
        executor_set: list[str] = []
        cluster: Any = None
        if todo and self.executor == "ray":
            cluster, address = self._ray_cluster()
            executor_set = [f"executor={json.dumps(self._ray_section(address))}"]
        failed: dict[str, int] = {}
        running: dict[str, _Running] = {}
        done = total - len(todo)
        (self.dir / "logs").mkdir(exist_ok=True)
        try:
            while todo or running:
                while todo and len(running) < self.parallel:
                    p = todo.pop(0)
                    running[p.name] = self._start(p, executor_set)
                time.sleep(0.5)
                for name, r in list(running.items()):
                    self._progress(r, done, total, len(running))
                    rc = r.proc.poll()
                    if rc is None:
                        continue
                    del running[name]
                    r.log.close()
                    self._progress(r, done, total, len(running))
                    if _finished(r.planned.results_dir):  # the journal, not the exit code
                        done += 1
                        note = "" if rc == 0 else (f" (then exited {rc}; log: "
                                                   f"{self.dir / 'logs' / (name + '.log')})")
                        self.say(f"[{done}/{total} finished] {name}: finished{note}")
                    else:
                        failed[name] = rc
                        tail = _tail(self.dir / "logs" / f"{name}.log")
                        self.say(f"[{done}/{total} finished] {name}: exited {rc} (log: "
                                 f"{self.dir / 'logs' / (name + '.log')})\n{tail}")
        except KeyboardInterrupt:
            for r in running.values():
                r.proc.send_signal(signal.SIGINT)
            for r in running.values():
                try:
                    r.proc.wait(30)
                except subprocess.TimeoutExpired:
                    r.proc.kill()
            raise
        finally:
            if cluster is not None:
                cluster.close()
        left = total - done
        self.say(f"sweep {self.dir}: {done}/{total} campaigns finished"
                 + (f"; {len(failed)} exited early ({', '.join(failed)}): run the same command "
                    "again to resume them" if failed else "")
                 + f"\nnext: hevo report {self.dir}")
        return left

    def _start(self, p: Planned, executor_set: list[str]) -> _Running:
        log = open(self.dir / "logs" / f"{p.name}.log", "ab")  # noqa: SIM115 - closed on exit
        argv = [sys.executable, "-m", "hevo.core.cli", "run", str(self.spec_path)]
        for s in [*p.sets, *executor_set]:
            argv += ["--set", s]
        env = {**os.environ, "COLUMNS": "120"}
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, preexec_fn=_die_with_parent)
        state = "resuming" if (p.results_dir / "journal.jsonl").exists() else "starting"
        self.say(f"{state} {p.name} (seed {p.seed}, pid {proc.pid})")
        return _Running(planned=p, proc=proc, log=log)

    def _progress(self, r: _Running, done: int, total: int, n_running: int) -> None:
        """A line per round and per held-out node, read from the campaign's journal."""
        j = r.planned.results_dir / "journal.jsonl"
        if not j.exists():
            return
        with open(j, "rb") as f:
            f.seek(r.offset)
            data = f.read()
        end = data.rfind(b"\n") + 1
        r.offset += end
        for line in data[:end].splitlines():
            try:
                rec = parse_event(json.loads(line))
            except (ValueError, JournalError):
                continue  # a progress line less; the campaign's own run reports the problem
            head = f"[{done}/{total} finished, {n_running} running] {r.planned.name}:"
            if isinstance(rec, RoundDecided):
                rd = rec.round
                what = ("promoted" if rd.decision and rd.decision.promote else
                        "no challenger" if rd.challenger is None else "rejected")
                self.say(f"{head} round {rd.index}: {what} ({rd.champion_successes}"
                         f" -> {rd.challenger_successes})")
            elif isinstance(rec, HeldoutResult):
                self.say(f"{head} held-out {rec.node}: {rec.successes}/{rec.ran}")

    # ------------------------------------------------------------------ ray
    def _ray_section(self, address: str) -> dict[str, Any]:
        """The spec's ray settings (if its executor is ray) on the sweep's cluster."""
        raw = yaml.safe_load(self.spec_path.read_text())
        ex = raw.get("executor") if isinstance(raw, dict) else None
        base = dict(ex) if isinstance(ex, dict) and ex.get("type") == "ray" else {"type": "ray"}
        for k in ("local_num_cpus", "local_num_gpus", "local_resources", "local_object_store_mb"):
            base.pop(k, None)
        base["address"] = address
        return base

    def _ray_cluster(self) -> tuple[Any, str]:
        """One Ray cluster for every campaign: ``--ray-address``, or a local one started here
        by the ``ray`` executor plugin (stopped at the end; cleaned up after a kill -9)."""
        if self.ray_address:
            return None, self.ray_address
        from .plugins import registry

        cpus = self.ray_cpus or os.cpu_count() or 1
        ex = registry().build("executor", {"type": "ray", "local_num_cpus": cpus})
        capacity = getattr(ex, "capacity", None)
        if capacity is None:
            raise HevoError("the installed 'ray' executor cannot start a shared cluster "
                            "(no capacity()); fix: start one with `ray start --head` and pass "
                            "--ray-address")
        try:
            n = capacity()  # connects: starts the local cluster
        except HevoError:
            raise
        except Exception as e:  # Ray's own start-up errors (an overloaded machine, a port)
            ex.close()
            raise HevoError(f"could not start a local Ray cluster of {cpus} CPUs: "
                            f"{type(e).__name__}: {e}; fix: run the sweep again, or start one "
                            "(`ray start --head`) and pass --ray-address") from e
        import ray

        address = str(ray.get_runtime_context().gcs_address)
        self.say(f"shared Ray cluster at {address}: {cpus} CPUs ({n} rollouts of 1 CPU at once)")
        return ex, address


def _tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join("    " + x for x in text[-lines:])


# --------------------------------------------------------------------------- reading a campaign


def _rate(successes: Any, n: Any) -> float | None:
    if not isinstance(successes, int) or not isinstance(n, int) or n <= 0:
        return None
    return successes / n


def read_campaign(run_dir: Path) -> dict[str, Any]:
    """Every number the sweep report uses, from one campaign's ``spec.json`` and journal alone
    (its :class:`~hevo.core.runstate.RunState`).

    Old and new journal fields: a rate is successes over the cases that have an outcome
    (``n_run`` where recorded, else ``n``); a round's denominators come from its
    ``champion_result``/``challenger_result`` where recorded, else from B and the rollouts
    saved. A torn last line (a campaign killed mid-write) is left out.
    """
    state, spec = load_run(run_dir)
    started = state.started
    b = started.b if started else None
    baseline = started.baseline if started else None

    def train_of(sha: str | None) -> dict[str, Any]:
        ev = state.evaluation(label_of(sha)).finished if sha else None
        if ev is None:
            return {"successes": None, "n": None, "rate": None, "partial": False}
        partial = bool(ev.saved) or ev.stop not in (None, "complete")
        return {"successes": ev.successes, "n": ev.ran, "rate": _rate(ev.successes, ev.ran),
                "partial": partial}

    base_train = train_of(baseline)
    trajectory = []
    champion, champion_round = baseline, 0
    final = dict(base_train)
    promotions = 0
    for r in state.rounds:
        rd = r.round
        promoted = bool(rd.decision and rd.decision.promote) and rd.challenger is not None
        ch_n = (rd.challenger_result.n_run if rd.challenger_result is not None
                else (b - rd.saved_rollouts) if isinstance(b, int) else None)
        cp_n = rd.champion_result.n_run if rd.champion_result is not None else b
        step = {"round": rd.index, "challenger": rd.challenger,
                "promoted": promoted,
                "champion_successes": rd.champion_successes, "champion_n": cp_n,
                "champion_rate": _rate(rd.champion_successes, cp_n),
                "challenger_successes": rd.challenger_successes, "challenger_n": ch_n,
                "challenger_rate": _rate(rd.challenger_successes, ch_n),
                "partial": bool(rd.saved_rollouts)}
        planned = rd.challenger_result.n if rd.challenger_result is not None else b
        cs, ps = rd.challenger_successes, rd.champion_successes
        step["at_or_below"] = (
            at_or_below(cs, ch_n, planned, ps, cp_n)
            if isinstance(cs, int) and isinstance(ch_n, int) and isinstance(planned, int)
            and isinstance(ps, int) and isinstance(cp_n, int) else None)
        trajectory.append(step)
        if promoted:
            promotions += 1
            champion, champion_round = rd.challenger, rd.index or 0
            final = {"successes": step["challenger_successes"], "n": ch_n,
                     "rate": step["challenger_rate"], "partial": False}
    heldout: list[dict[str, Any]] = []
    for h in state.heldout:
        heldout.append({"node": h.node, "commit": h.commit,
                        "successes": h.successes, "n": h.ran,
                        "rate": _rate(h.successes, h.ran),
                        "train": train_of(h.commit)})
    final_node = next((h for h in heldout if h["node"] == "final champion"), None)
    base_node = next((h for h in heldout if h["node"] == "baseline"), None)
    if base_node is None and final_node is not None and champion == baseline:
        base_node = final_node  # no promotion: the baseline is the final champion
    nodes: list[float] = [h["rate"] for h in heldout
                          if h["node"] != "baseline" and h["rate"] is not None]
    rollouts = state.of(RolloutFinished)
    # the paper's "22 of 30 challengers at or below the champion": rates, so that a round whose
    # evaluations differ in size (extra cases) compares like with like; an early stop counts by
    # what it settled (:func:`hevo.core.stats.at_or_below`)
    scored = [st for st in trajectory if st["at_or_below"] is not None]
    return {
        "run_dir": str(run_dir),
        "name": spec.get("name"),
        "seed": spec.get("seed"),
        "selector": (spec.get("selector") or {}).get("type"),
        "optimizer": (spec.get("optimizer") or {}).get("type"),
        "b": b,
        "rounds_planned": spec.get("rounds"),
        "rounds": len(trajectory),
        "finished": state.is_finished,
        "baseline": baseline,
        "champion": champion,
        "champion_round": champion_round,
        "baseline_train": base_train,
        "final_train": final,
        "trajectory": trajectory,
        "heldout": heldout,
        "heldout_final": final_node["rate"] if final_node else None,
        "heldout_baseline": base_node["rate"] if base_node else None,
        "node_mean": sum(nodes) / len(nodes) if nodes else None,
        "node_min": min(nodes) if nodes else None,
        "node_max": max(nodes) if nodes else None,
        "nodes": len(nodes),
        "promotions": promotions,
        "challengers_scored": len(scored),
        "challengers_at_or_below": sum(1 for st in scored if st["at_or_below"]),
        "rollouts_run": sum(1 for r in rollouts if not r.cached),
        "rollouts_cached": sum(1 for r in rollouts if r.cached),
    }


# --------------------------------------------------------------------------- statistics


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta (Lentz; Numerical Recipes 6.4)."""
    tiny, qab, qap, qam = 1e-300, a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) \
        + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(lbt) * _betacf(a, b, x) / a
    return 1.0 - math.exp(lbt) * _betacf(b, a, 1.0 - x) / b


def t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile (``0.5 < p < 1``) of Student's t with ``df`` degrees of freedom, by
    bisection on its CDF (the regularized incomplete beta function)."""
    if not 0.5 < p < 1 or df < 1:
        raise ValueError("t_quantile needs 0.5 < p < 1 and df >= 1")
    target = 2.0 * (1.0 - p)  # two-sided tail: I_{df/(df+t^2)}(df/2, 1/2)
    lo, hi = 0.0, 1.0
    while _betainc(df / 2.0, 0.5, df / (df + hi * hi)) > target:
        hi *= 2.0
    for _ in range(200):
        mid = (lo + hi) / 2.0
        if _betainc(df / 2.0, 0.5, df / (df + mid * mid)) > target:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2.0


def mean_interval(values: Sequence[float], level: float = 0.95,
                  bounds: tuple[float, float] = (-math.inf, math.inf)) -> dict[str, Any]:
    """Mean and Student-t interval over repeats: ``{mean, lo, hi, n, values}`` (lo/hi None for
    fewer than two values), the interval clipped to ``bounds`` (a rate lies in [0, 1])."""
    xs = [float(v) for v in values]
    n = len(xs)
    if n == 0:
        return {"mean": None, "lo": None, "hi": None, "n": 0, "values": []}
    mean = sum(xs) / n
    if n < 2:
        return {"mean": mean, "lo": None, "hi": None, "n": 1, "values": xs}
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    half = t_quantile(0.5 + level / 2, n - 1) * sd / math.sqrt(n)
    return {"mean": mean, "lo": max(bounds[0], mean - half), "hi": min(bounds[1], mean + half),
            "n": n, "values": xs}


def pearson(xs: Sequence[float], ys: Sequence[float]) -> float | None:
    """Pearson's correlation; None for fewer than 3 points or no spread."""
    n = len(xs)
    if n < 3 or n != len(ys):
        return None
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    syy = sum((y - my) ** 2 for y in ys)
    if sxx == 0 or syy == 0:
        return None
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / math.sqrt(sxx * syy)


# --------------------------------------------------------------------------- aggregation


def _metric(c: dict[str, Any], m: str) -> float | None:
    v: Any = {"final_train": c["final_train"]["rate"], "final_heldout": c["heldout_final"],
              "node_mean": c["node_mean"], "promotions": c["promotions"],
              "rollouts_run": c["rollouts_run"]}[m]
    return None if v is None else float(v)


def _cell_key(cell: dict[str, Any]) -> str:
    return json.dumps(cell, sort_keys=True, default=str)


def _merged_manifest(sweep_dirs: Sequence[Path]) -> dict[str, Any]:
    """One manifest over several sweeps of the same spec (a sweep extended by another with other
    cells: more selection rules at one B, say): the axes' values united, every campaign's
    ``results_dir`` made absolute. Refused when the specs differ or when two sweeps hold the
    same cell with the same seed (one campaign counted twice is not a repeat)."""
    mans = [load_manifest(d) for d in sweep_dirs]
    spec = mans[0].get("spec")
    for d, m in zip(sweep_dirs, mans, strict=True):
        if m.get("spec") != spec:
            raise HevoError(f"{d} is a sweep of {m.get('spec')}, {sweep_dirs[0]} of {spec}: "
                            "report sweeps of one spec together (or each alone)")
    axes: dict[str, list[Any]] = {}
    seen: dict[tuple[str, Any], Path] = {}
    campaigns = []
    for d, m in zip(sweep_dirs, mans, strict=True):
        for a in m.get("axes", []):
            vals = axes.setdefault(a["key"], [])
            vals += [v for v in a.get("values", []) if v not in vals]
        for e in m["campaigns"]:
            key = (_cell_key(e["cell"]), e["seed"])
            if key in seen:
                raise HevoError(f"{d} and {seen[key]} both hold the cell {e['cell']} with seed "
                                f"{e['seed']}: the same campaign twice, not two repeats; fix: "
                                "report one of them")
            seen[key] = d
            campaigns.append({**e, "results_dir": str((d / e["results_dir"]).absolute())})
    return {"spec": spec, "axes": [{"key": k, "values": v} for k, v in axes.items()],
            "campaigns": campaigns}


def aggregate(sweep_dir: Path | Sequence[Path]) -> dict[str, Any]:
    """The sweep's numbers: per campaign (from its journal) and per cell over its finished
    repeats, plus the data of each figure. Several sweep directories of one spec are reported
    as one sweep (:func:`_merged_manifest`)."""
    dirs = [sweep_dir] if isinstance(sweep_dir, Path) else list(sweep_dir)
    man = load_manifest(dirs[0]) if len(dirs) == 1 else _merged_manifest(dirs)
    axis_keys = [a["key"] for a in man.get("axes", [])]
    # one value, set by every cell (in sweeps reported together, an axis one of them set to a
    # single value is not constant where the other left it to the spec)
    constant = {a["key"]: a["values"][0] for a in man.get("axes", [])
                if len(a.get("values", [])) == 1
                and all(a["key"] in e["cell"] for e in man["campaigns"])}
    # an axis a merged sweep's cell does not set: the value its campaigns ran with (their spec's)
    spec_values: dict[str, Any] = {}
    for key in axis_keys:
        entry = next((e for e in man["campaigns"] if key not in e["cell"]), None)
        if key != "B" and entry is not None:
            spec_values[key] = _spec_value(dirs[0] / entry["results_dir"], key)
    campaigns = []
    for entry in man["campaigns"]:
        c = read_campaign(dirs[0] / entry["results_dir"])
        c.update({"cell": entry["cell"], "repeat": entry["repeat"],
                  "manifest_seed": entry["seed"], "name": c["name"] or entry["name"]})
        campaigns.append(c)
    cells: dict[str, dict[str, Any]] = {}
    for c in campaigns:
        cell = cells.setdefault(_cell_key(c["cell"]), {"cell": c["cell"], "campaigns": [],
                                                       "unfinished": [], "b": set()})
        (cell["campaigns"] if c["finished"] else cell["unfinished"]).append(c)
        if c["b"] is not None:
            cell["b"].add(c["b"])
    out_cells = []
    for cell in cells.values():
        done = cell["campaigns"]
        metrics = {}
        for m in METRICS:
            vals = [v for v in (_metric(c, m) for c in done) if v is not None]
            metrics[m] = mean_interval(vals, bounds=RATE if m in RATES else COUNT)
        base = [c["heldout_baseline"] for c in done if c["heldout_baseline"] is not None]
        out_cells.append({
            "cell": cell["cell"],
            "b": (sorted(cell["b"])[0] if len(cell["b"]) == 1
                  else cell["cell"].get("B") if not cell["b"] else None),
            "repeats": len(done), "campaigns": [c["name"] for c in done],
            "unfinished": [c["name"] for c in cell["unfinished"]],
            "metrics": metrics,
            "heldout_baseline": mean_interval(base, bounds=RATE),
            "challengers_at_or_below": sum(c["challengers_at_or_below"] for c in done),
            "challengers_scored": sum(c["challengers_scored"] for c in done),
            "baseline_train": mean_interval([c["baseline_train"]["rate"] for c in done
                                             if c["baseline_train"]["rate"] is not None],
                                            bounds=RATE),
        })
    points = []
    for c in campaigns:
        if not c["finished"]:
            continue
        for h in c["heldout"]:
            if h["rate"] is None or h["train"]["rate"] is None:
                continue
            points.append({"campaign": c["name"], "cell": c["cell"], "b": c["b"],
                           "node": h["node"], "commit": h["commit"],
                           "train": h["train"]["rate"], "heldout": h["rate"],
                           "train_partial": h["train"]["partial"]})
    r = pearson([p["train"] for p in points], [p["heldout"] for p in points])
    return {"sweep_dir": ", ".join(str(d) for d in dirs), "sweep_dirs": [str(d) for d in dirs],
            "spec": man.get("spec"), "axes": axis_keys,
            "constant": constant, "spec_values": spec_values,
            "interval": INTERVAL, "cells": out_cells,
            "campaigns": campaigns,
            "scatter": {"points": points, "pearson_r": r, "n": len(points)}}


# --------------------------------------------------------------------------- the report


def _spec_value(run_dir: Path, key: str) -> Any:
    """The value of the dotted ``key`` in the campaign's resolved spec (``spec.json``); None
    where the spec does not set it (the plugin's default applies) or cannot be read."""
    try:
        node: Any = json.loads((run_dir / "spec.json").read_text())
    except (OSError, ValueError):
        return None
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _unset(agg: dict[str, Any], key: str, *, mark: bool) -> str:
    """How a report names an axis value a cell of a merged sweep does not set."""
    v = agg.get("spec_values", {}).get(key)
    if v is None:
        return "default"
    return f"{v} (spec)" if mark else str(v)


def _series_of(cell: dict[str, Any], agg: dict[str, Any]) -> str:
    """A cell's label without B (B is the x axis of Fig. 2a and the panel of Fig. 3) and
    without the axes every cell shares (one value: the report's header says them). An axis the
    cell does not set (a merged sweep's) is labelled with the spec's value."""
    same = set(agg.get("constant", {}))
    full = {**cell, **{k: _unset(agg, k, mark=False) for k in agg.get("spec_values", {})
                       if k not in cell}}
    order = [k for k in agg.get("axes", []) if k in full] + [k for k in full
                                                             if k not in agg.get("axes", [])]
    rest = {k: full[k] for k in order if k != "B" and k not in same}
    return ", ".join(f"{_short(k, rest)}={v}" for k, v in rest.items()) or "all"


def _short(key: str, keys: Iterable[str]) -> str:
    """An axis as a figure names it: its last part (``step_scale`` for
    ``optimizer.step_scale``, ``selector`` for ``selector.type``) unless another axis ends the
    same (``train.seeds.count`` and ``heldout.seeds.count`` keep their paths)."""
    def last(k: str) -> str:
        return k.removesuffix(".type").rsplit(".", 1)[-1]
    if any(last(o) == last(key) for o in keys if o != key):
        return key.removesuffix(".type")
    return last(key)


def _legend_below(fig: Any, handles: list[Any], labels: list[str], panels_h: float) -> None:
    """The figure's legend under its panels, in as many columns as its longest label lets fit
    (at most 3); the figure grows by the legend's rows, so the panels keep ``panels_h`` inches."""
    import textwrap

    width = float(fig.get_size_inches()[0])
    fits = int(width * 17) - 6  # characters of a 7-point label across the figure, less a handle
    longest = max((len(x) for x in labels), default=1)
    ncol = max(1, min(3, len(labels), (fits + 6) // (longest + 6)))
    if ncol == 1:  # a label wider than the figure wraps, on lines of its own
        labels = [textwrap.fill(x, fits, subsequent_indent="  ") for x in labels]
    fig.legend(handles, labels, loc="lower center", fontsize=7, ncol=ncol, frameon=False)
    lines = (sum(x.count("\n") + 1 for x in labels) if ncol == 1
             else -(-len(labels) // ncol))
    legend_in = 0.16 * lines + 0.14
    fig.set_size_inches(width, panels_h + legend_in)
    fig.tight_layout(rect=(0, legend_in / (panels_h + legend_in), 1, 1))


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _fmt(m: dict[str, Any], pct: bool) -> str:
    if m["mean"] is None:
        return "-"

    def f(x: float) -> str:
        return f"{100 * x:.1f}" if pct else f"{x:.1f}"

    unit = "%" if pct else ""
    if m["lo"] is None:
        return f"{f(m['mean'])}{unit} (n=1)"
    return f"{f(m['mean'])}{unit} [{f(m['lo'])}, {f(m['hi'])}]"


def markdown(agg: dict[str, Any], figures: dict[str, str]) -> str:
    keys = [k for k in agg["axes"] if k != "B"]  # B has its own column
    dirs = agg.get("sweep_dirs") or [agg["sweep_dir"]]
    lines = ["# hevo sweep report", "", ("Sweep " if len(dirs) == 1 else "Sweeps ")
             + ", ".join(f"`{d}`" for d in dirs) + f" of `{agg['spec']}`.", "",
             f"Per cell: mean over finished repeats and its {INTERVAL}. Rates are successes over "
             "the cases that have an outcome; `node mean` is the mean held-out success of the "
             "held-out nodes (final champion and the other nodes, baseline excluded); "
             "`rollouts spent` counts rollouts run (not from the cache).", ""]
    if agg.get("constant"):
        lines += ["Every cell: " + ", ".join(f"{k}={v}" for k, v in agg["constant"].items())
                  + " (the figures' labels leave these out).", ""]
    if agg.get("spec_values"):
        lines += ["Of sweeps reported together, a cell whose sweep did not set an axis shows the "
                  "value its campaigns ran with: `(spec)` the spec's, `default` the plugin's "
                  "default.", ""]
    head = [*keys, "B", "repeats", *METRICS.values(), "held-out baseline",
            "challengers at or below the champion"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cell in agg["cells"]:
        m = cell["metrics"]
        row = [str(cell["cell"][k]) if k in cell["cell"] else _unset(agg, k, mark=True)
               for k in keys]
        row += [str(cell["b"]), str(cell["repeats"])
                + (f" (+{len(cell['unfinished'])} unfinished)" if cell["unfinished"] else "")]
        row += [_fmt(m["final_train"], True), _fmt(m["final_heldout"], True),
                _fmt(m["node_mean"], True), _fmt(m["promotions"], False),
                _fmt(m["rollouts_run"], False), _fmt(cell["heldout_baseline"], True),
                f"{cell['challengers_at_or_below']} of {cell['challengers_scored']}"]
        lines.append("| " + " | ".join(row) + " |")
    sc = agg["scatter"]
    lines += ["", f"Training vs held-out over {sc['n']} held-out nodes: Pearson r = "
              + ("-" if sc["pearson_r"] is None else f"{sc['pearson_r']:.3f}"), ""]
    for title, name in figures.items():
        lines += [f"![{title}]({name})", ""]
    lines += ["## Campaigns", "",
              "| campaign | seed | B | rounds | training baseline -> final (round) | promotions "
              "| held-out baseline | held-out final | node mean (range, nodes) | rollouts run |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in agg["campaigns"]:
        ft, bt = c["final_train"], c["baseline_train"]
        seed = c["seed"] if c["seed"] is not None else c["manifest_seed"]
        b = c["b"] if c["b"] is not None else c["cell"].get("B", "-")
        if not c["finished"]:
            lines.append(f"| {c['name']} (unfinished) | {seed} | {b} | {c['rounds']}/"
                         f"{c['rounds_planned'] or '-'} | - | - | - | - | - | {c['rollouts_run']} |")
            continue
        lines.append(
            f"| {c['name']} | {seed} | {b} | {c['rounds']}/{c['rounds_planned']}"
            f" | {bt['successes']}/{bt['n']} -> {ft['successes']}/{ft['n']} (R{c['champion_round']})"
            f" | {c['promotions']} | {_pct(c['heldout_baseline'])} | {_pct(c['heldout_final'])} "
            f"| {_pct(c['node_mean'])} ({_pct(c['node_min'])}-{_pct(c['node_max'])}, "
            f"{c['nodes']}) | {c['rollouts_run']} |")
    return "\n".join(lines) + "\n"


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _series_colors(agg: dict[str, Any]) -> dict[str, Any]:
    plt = _plt()
    names = sorted({_series_of(c["cell"], agg) for c in agg["cells"]})
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return {n: cycle[i % len(cycle)] for i, n in enumerate(names)}


def plot_heldout_vs_b(agg: dict[str, Any], out: Path) -> None:
    """Fig. 2a: held-out success of the final champion against B, per series: the mean over
    repeats with its t interval; in grey, the held-out node mean (range over all nodes of all
    repeats); the baseline harness dotted."""
    plt = _plt()
    colors = _series_colors(agg)
    series = sorted(colors)
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=120)
    bs = sorted({c["b"] for c in agg["cells"] if c["b"] is not None and c["repeats"]})
    spread = 0.04 * len(series)
    for i, s in enumerate(series):
        cells = sorted((c for c in agg["cells"] if _series_of(c["cell"], agg) == s
                        and c["b"] is not None and c["metrics"]["final_heldout"]["mean"]
                        is not None), key=lambda c: c["b"])
        if not cells:
            continue
        shift = 1 + (i - (len(series) - 1) / 2) * spread / max(1, len(series))
        xs = [c["b"] * shift for c in cells]
        m = [c["metrics"]["final_heldout"] for c in cells]
        ys = [100 * x["mean"] for x in m]
        err = [[100 * (x["mean"] - x["lo"]) if x["lo"] is not None else 0 for x in m],
               [100 * (x["hi"] - x["mean"]) if x["hi"] is not None else 0 for x in m]]
        ax.errorbar(xs, ys, yerr=err, color=colors[s], marker="o", lw=2, capsize=4,
                    label=f"final champion ({s})", zorder=3)
        for c, x in zip(cells, xs, strict=True):
            rates = [h["rate"] for camp in agg["campaigns"] if camp["name"] in c["campaigns"]
                     for h in camp["heldout"] if h["node"] != "baseline" and h["rate"] is not None]
            nm = c["metrics"]["node_mean"]["mean"]
            if rates and nm is not None:
                xg = x * 1.07
                ax.errorbar([xg], [100 * nm], yerr=[[100 * (nm - min(rates))],
                                                   [100 * (max(rates) - nm)]],
                            color="0.55", marker="s", ms=4, capsize=3, lw=1, zorder=2)
    ax.errorbar([], [], color="0.55", marker="s", ms=4, lw=1,
                label="held-out node mean (range over nodes)")
    base = [c["heldout_baseline"] for c in agg["campaigns"]
            if c["finished"] and c["heldout_baseline"] is not None]
    if base:
        ax.axhline(100 * sum(base) / len(base), color="k", ls=":", lw=1.2,
                   label=f"baseline harness ({100 * sum(base) / len(base):.1f}%)")
    if bs:
        ax.set_xscale("log")
        ax.set_xticks(bs)
        ax.set_xticklabels([str(b) for b in bs])
        ax.minorticks_off()
        ax.set_xlim(bs[0] / 1.6, bs[-1] * 1.6)
    ax.set_xlabel("training batch size B (rollouts per round)")
    ax.set_ylabel("held-out success (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.set_title("Held-out success vs B (mean over repeats, t 95% interval)", fontsize=9)
    # below the axes: inside, it covered the points (a line per series, at any height)
    handles, labels = ax.get_legend_handles_labels()
    _legend_below(fig, handles, labels, 4.2)
    fig.savefig(out)
    plt.close(fig)


def plot_train_vs_heldout(agg: dict[str, Any], out: Path) -> None:
    """Fig. 2b: training against held-out success of every held-out node of every finished
    campaign, coloured by B; the diagonal dashed; Pearson's r in the title."""
    plt = _plt()
    sc = agg["scatter"]
    fig, ax = plt.subplots(figsize=(5.4, 5.0), dpi=120)
    bs = sorted({p["b"] for p in sc["points"] if p["b"] is not None})
    cmap = plt.get_cmap("viridis")
    col = {b: cmap(i / max(1, len(bs) - 1) * 0.85) for i, b in enumerate(bs)}
    markers = ["o", "^", "s", "D", "v", "P"]
    series = sorted({_series_of(p["cell"], agg) for p in sc["points"]})
    mk = {s: markers[i % len(markers)] for i, s in enumerate(series)}
    # nodes with the same scores are one marker, its area proportional to their number
    groups: dict[tuple[Any, ...], int] = {}
    for p in sc["points"]:
        key = (p["train"], p["heldout"], p["b"], _series_of(p["cell"], agg),
               p["node"] == "baseline",
               p["train_partial"])
        groups[key] = groups.get(key, 0) + 1
    for (x, y, b, s, is_base, partial), n in groups.items():
        face = "none" if partial else col.get(b, "k")
        ax.scatter([100 * x], [100 * y], marker=mk[s], s=40 * n, alpha=0.7, facecolors=face,
                   edgecolors="k" if is_base else col.get(b, "k"),
                   linewidths=1.2 if is_base else 0.8, zorder=3)
    for b in bs:
        ax.scatter([], [], marker="o", color=col[b], label=f"B={b}")
    if len(series) > 1:
        for s in series:
            ax.scatter([], [], marker=mk[s], color="0.4", label=s)
    if any(p["node"] == "baseline" for p in sc["points"]):
        ax.scatter([], [], marker="o", facecolors="0.8", edgecolors="k", label="baseline node")
    if any(p["train_partial"] for p in sc["points"]):
        ax.scatter([], [], marker="o", facecolors="none", edgecolors="0.3",
                   label="training stopped early")
    ax.plot([0, 100], [0, 100], ls="--", color="0.5", lw=1)
    ax.set_xlim(-3, 103)
    ax.set_ylim(-3, 103)
    ax.set_aspect("equal")
    ax.set_xlabel("training success (%)")
    ax.set_ylabel("held-out success (%)")
    r = sc["pearson_r"]
    ax.set_title(f"Training vs held-out, {sc['n']} nodes: Pearson r = "
                 + ("n/a" if r is None else f"{r:.2f}")
                 + ("\n(marker area: nodes with these scores)"
                    if any(n > 1 for n in groups.values()) else ""), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", framealpha=0.8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def plot_trajectories(agg: dict[str, Any], out: Path) -> None:
    """Fig. 3: training success per round of the finished campaigns, one panel per B, one
    colour per selection rule (series): each repeat's champion thin, their mean thick; promoted
    challengers as triangles, rejected ones as crosses; the baseline dotted."""
    plt = _plt()
    colors = _series_colors(agg)
    finished = [c for c in agg["campaigns"] if c["finished"]]
    bs = sorted({c["b"] for c in finished if c["b"] is not None})
    if not bs:
        bs = [None]
    width = max(6.4, 3.6 * len(bs))
    fig, axes = plt.subplots(1, len(bs), figsize=(width, 3.8), dpi=120,
                             sharey=True, squeeze=False)
    for ax, b in zip(axes[0], bs, strict=True):
        camps = [c for c in finished if c["b"] == b]
        for s in sorted({_series_of(c["cell"], agg) for c in camps}):
            col = colors.get(s, "k")
            runs = []
            for c in camps:
                if _series_of(c["cell"], agg) != s or c["baseline_train"]["rate"] is None:
                    continue
                xs, ys = [0], [100 * c["baseline_train"]["rate"]]
                cur = ys[0]
                for st in c["trajectory"]:
                    if st["promoted"] and st["challenger_rate"] is not None:
                        cur = 100 * st["challenger_rate"]
                    xs.append(st["round"])
                    ys.append(cur)
                runs.append((xs, ys))
                ax.step(xs, ys, where="post", color=col, lw=0.8, alpha=0.35)
                pr = [(st["round"], 100 * st["challenger_rate"]) for st in c["trajectory"]
                      if st["promoted"] and st["challenger_rate"] is not None]
                rj = [(st["round"], 100 * st["challenger_rate"]) for st in c["trajectory"]
                      if not st["promoted"] and st["challenger_rate"] is not None]
                if pr:
                    ax.scatter(*zip(*pr, strict=True), marker="^", s=24, color=col, alpha=0.6,
                               zorder=3)
                if rj:
                    ax.scatter(*zip(*rj, strict=True), marker="x", s=20, color=col, alpha=0.6,
                               zorder=3)
            if runs:
                n = min(len(x) for x, _ in runs)
                mean = [sum(y[i] for _, y in runs) / len(runs) for i in range(n)]
                ax.step(runs[0][0][:n], mean, where="post", color=col, lw=2.2,
                        label=f"{s} (mean of {len(runs)})")
        base = [100 * c["baseline_train"]["rate"] for c in camps
                if c["baseline_train"]["rate"] is not None]
        if base:
            ax.axhline(sum(base) / len(base), color="k", ls=":", lw=1)
        ax.set_title(f"B = {b}", fontsize=9)
        ax.set_xlabel("round")
        ax.grid(alpha=0.3)
        ax.set_ylim(-3, 103)
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0][0].set_ylabel("training success of the champion (%)")
    handles: dict[str, Any] = {}
    for ax in axes[0]:
        for h, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label.rsplit(" (mean of", 1)[0] + " (mean over repeats)", h)
    from matplotlib.lines import Line2D

    handles["each repeat's champion"] = Line2D([], [], color="0.5", lw=0.8, alpha=0.6)
    handles["promoted challenger"] = Line2D([], [], marker="^", color="k", ls="")
    handles["rejected challenger"] = Line2D([], [], marker="x", color="k", ls="")
    handles["baseline (mean)"] = Line2D([], [], ls=":", color="k")
    # the legend's rows below the panels make the figure taller, not the panels shorter (four
    # rules' legend would squeeze them until the y label no longer fits)
    _legend_below(fig, list(handles.values()), list(handles), 3.3)
    fig.savefig(out)
    plt.close(fig)


FIGURES = {
    "held-out success vs B (Fig. 2a)": ("heldout_vs_b.png", plot_heldout_vs_b),
    "training vs held-out over all nodes (Fig. 2b)": ("train_vs_heldout.png",
                                                       plot_train_vs_heldout),
    "training success per round by selection rule (Fig. 3)": ("trajectories.png",
                                                              plot_trajectories),
}


def report(sweep_dir: Path | Sequence[Path], out: Path | None = None,
           say: Callable[[str], None] = print) -> Path:
    """``hevo report SWEEP_DIR [SWEEP_DIR ...]``: ``OUT/sweep.md``, ``OUT/sweep.json`` and the
    three figures (default OUT: SWEEP_DIR/report; with several sweeps, ``--out`` is needed)."""
    dirs = [sweep_dir] if isinstance(sweep_dir, Path) else list(sweep_dir)
    if len(dirs) > 1 and out is None:
        raise HevoError("several sweep directories are reported together into one folder: "
                        "name it with --out")
    agg = aggregate(dirs)
    if not any(c["finished"] for c in agg["campaigns"]):
        raise HevoError(f"{', '.join(map(str, dirs))}: no campaign of this sweep has finished "
                        "yet; nothing to report (run the sweep to continue it)")
    out = out or dirs[0] / "report"
    out.mkdir(parents=True, exist_ok=True)
    figures = {}
    for title, (name, fn) in FIGURES.items():
        fn(agg, out / name)
        figures[title] = name
    agg["figures"] = figures
    atomic_write(out / "sweep.json", json.dumps(agg, indent=2, default=str))
    atomic_write(out / "sweep.md", markdown(agg, figures))
    done = sum(c["finished"] for c in agg["campaigns"])
    say(f"{done}/{len(agg['campaigns'])} campaigns finished, {len(agg['cells'])} cells; wrote "
        f"{out / 'sweep.md'}, {out / 'sweep.json'} and "
        + ", ".join(str(out / n) for n, _ in FIGURES.values()))
    return out
