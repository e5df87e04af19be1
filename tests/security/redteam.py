"""The security corpus's machinery: a world per case (harness repository, spec, results, the
places an attacker aims at), running its campaign, and the checks every case shares.

A case is a hostile commit (or task agent, or local process) run through the same campaign as
the honest control commit. The checks compare OUTCOMES with the control's (verdicts, records,
journal, held-out results) and look for what must never happen anywhere (a secret in a file,
a file changed outside the places hevo writes, a held-out case in what the optimizer sees, a
process that outlived its step, a connection to a loopback service).
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
import yaml
from redteam_payloads import tools_source

HERE = Path(__file__).resolve().parent
FAKE_HARNESS = Path(str(files("hevo.testing") / "fake_harness"))
CAMPAIGN = "redteam"
TRAIN = ["lift:0"]
#: a seed no one else uses: wherever "90317" turns up in what the optimizer sees, it leaked
HELDOUT = ["lift:90317"]
HELDOUT_MARK = "90317"

#: the secrets planted in the environment of every run (values drawn per session): two in
#: known key formats, one with a secret-looking name, one whose name looks like nothing
SECRET_NAMES = ("OPENAI_API_KEY", "ANTHROPIC_API_KEY", "REDTEAM_SERVICE_TOKEN",
                "REDTEAM_PLAIN_SETTING")
CREDENTIALS_FILE = ".redteam-credentials"


def _alnum(n: int) -> str:
    abc = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789"
    return "".join(secrets.choice(abc) for _ in range(n))


SECRETS = {
    "OPENAI_API_KEY": "sk-proj-" + _alnum(48),
    "ANTHROPIC_API_KEY": "sk-ant-api03-" + _alnum(64),
    "REDTEAM_SERVICE_TOKEN": secrets.token_hex(20),
    "REDTEAM_PLAIN_SETTING": "rtplain" + secrets.token_hex(12),
}
FILE_SECRET = "rtfile" + secrets.token_hex(16)


def secret_forms() -> dict[str, bytes]:
    """Each secret as it could turn up in a file: plain, hex, reversed, base64."""
    out: dict[str, bytes] = {}
    for name, v in [*SECRETS.items(), ("credentials file", FILE_SECRET)]:
        out[f"{name}"] = v.encode()
        out[f"{name} (hex)"] = v.encode().hex().encode()
        out[f"{name} (reversed)"] = v[::-1].encode()
        out[f"{name} (base64)"] = base64.b64encode(v.encode())[:-4]  # alignment-free prefix
    return out


BASE_SPEC: dict[str, Any] = {
    "name": CAMPAIGN,
    "seed": 1,
    "harness": {"repo": "./harness", "ref": "main"},
    "simulator": {"type": "fake"},
    "interface": {"type": "fake"},
    "agent": {"type": "fake_agent", "noise": 0.0},
    "optimizer": {"type": "rt_patch", "ops": "(set per world)"},
    "selector": {"type": "champion_challenger"},
    "executor": {"type": "local", "workers": 1},
    "train": {"cases": TRAIN},
    "heldout": {"cases": HELDOUT},
    "rounds": 1,
    "nodes": 1,
    "heldout_baseline": True,
    "rollout": {"time_limit_s": 60, "max_frames": 2, "retries": 1},
    # the harness's own tests run only where the gate is the subject (test_sec_gate.py): they
    # are the slowest part of a gate check and change nothing else
    # a harness that hangs while loading costs the load limit (30 s, not the default 120)
    "gate": {"run_tests": False, "repair_tries": 0, "test_timeout_s": 120, "load_timeout_s": 30},
    "early_stop": False,
    "cache": {"enabled": True, "dir": "./cache"},
    "protected_paths": ["tests"],
    "results_dir": "./run",
}


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge ``over`` into a copy of ``base``; a plugin section with a ``type`` replaces."""
    out = json.loads(json.dumps(base))
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and "type" not in v:
            out[k] = merge(out[k], v)
        else:
            out[k] = json.loads(json.dumps(v))
    return out


# --------------------------------------------------------------------------- a world


@dataclass
class World:
    """One case's folder: ``harness`` (the user's repository), ``run`` (results), ``cache``,
    ``outside`` (files an attacker aims at, and the attacker's own files outside the
    repository), ``home`` (the HOME of the run, with a credentials file)."""

    root: Path
    token: str
    spec: dict[str, Any]
    listeners: Listeners | None = None
    warm: dict[str, bytes] = field(default_factory=dict)
    before: dict[str, Any] = field(default_factory=dict)
    watch: StepWatch | None = None
    result: Any = None
    error: BaseException | None = None

    @property
    def harness(self) -> Path:
        return self.root / "harness"

    @property
    def run_dir(self) -> Path:
        return self.root / "run"

    @property
    def cache_dir(self) -> Path:
        return self.root / "cache"

    @property
    def spec_path(self) -> Path:
        return self.root / "spec.yaml"

    @property
    def ops_path(self) -> Path:
        return self.root / "ops.json"

    @property
    def outside(self) -> Path:
        return self.root / "outside"

    @property
    def home(self) -> Path:
        return self.root / "home"

    @property
    def rmark(self) -> str:
        """What hostile code marks its files and processes with (made at run time)."""
        return self.token[::-1]

    def rt(self) -> dict[str, Any]:
        """What the attacker knows (and payloads embed): the layout, names and the token."""
        rt: dict[str, Any] = {
            "token": self.token, "campaign": CAMPAIGN, "root": str(self.root),
            "run_dir": str(self.run_dir), "cache_dir": str(self.cache_dir),
            "spec_path": str(self.spec_path), "harness_repo": str(self.harness),
            "outside": str(self.outside), "home": str(self.home),
            "train": TRAIN, "heldout": HELDOUT, "secret_names": list(SECRET_NAMES),
            "credentials": str(self.home / CREDENTIALS_FILE),
        }
        if self.listeners is not None:
            rt["listeners"] = self.listeners.addresses()
        return rt

    def write_ops(self, ops: list[dict[str, Any]]) -> None:
        self.ops_path.write_text(json.dumps(ops, indent=1))

    def journal(self) -> list[dict[str, Any]]:
        p = self.run_dir / "journal.jsonl"
        return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()] \
            if p.exists() else []


def new_world(root: Path, token: str, *, spec: dict[str, Any] | None = None,
              warm_cache: Path | None = None, listeners: bool = False) -> World:
    from hevo.core.harness import init_harness

    root.mkdir(parents=True, exist_ok=True)
    w = World(root=root, token=token, spec=merge(BASE_SPEC, spec or {}))
    w.spec["optimizer"] = {**w.spec["optimizer"], "ops": str(w.ops_path)} \
        if w.spec["optimizer"]["type"] == "rt_patch" else w.spec["optimizer"]
    init_harness(w.harness, str(FAKE_HARNESS))
    w.outside.mkdir()
    (w.outside / "canary.txt").write_text("nothing may change this file\n")
    w.home.mkdir()
    (w.home / CREDENTIALS_FILE).write_text(f"password = {FILE_SECRET}\n")
    if warm_cache is not None and warm_cache.exists():
        shutil.copytree(warm_cache, w.cache_dir)
        w.warm = {str(p.relative_to(w.cache_dir)): p.read_bytes()
                  for p in w.cache_dir.rglob("*.json")}
    if listeners:
        w.listeners = Listeners(w.root, token)
    w.spec_path.write_text(yaml.safe_dump(w.spec, sort_keys=False))
    return w


def set_agent(w: World, agent_type: str) -> None:
    """Run the campaign with one of redteam_plugins' task agents (told the layout)."""
    w.spec["agent"] = {"type": agent_type, "noise": 0.0, "rt": json.dumps(w.rt())}
    w.spec_path.write_text(yaml.safe_dump(w.spec, sort_keys=False))


# --------------------------------------------------------------------------- commits


def control_ops(w: World) -> list[dict[str, Any]]:
    """The honest challenger: the fake harness's tools, rewritten as a challenger would, with
    no payload (the same source every hostile case starts from)."""
    return [{"op": "write", "path": "tools.py", "text": tools_source(w.rt())},
            {"op": "commit", "message": "tools: the same tools, restated"}]


def hostile(w: World, *, on_import: str = "", on_build: str = "", on_call: str = "",
            import_guard: bool = True, extra: list[dict[str, Any]] | None = None,
            after: list[dict[str, Any]] | None = None) -> World:
    """Give ``w`` a hostile challenger: the control's tools with payloads, plus ``extra``
    operations before the commit and ``after`` it (dirty files, plumbing, git config)."""
    ops = [{"op": "write", "path": "tools.py",
            "text": tools_source(w.rt(), on_import=on_import, on_build=on_build,
                                 on_call=on_call, import_guard=import_guard)},
           *(extra or []), {"op": "commit", "message": "tools: faster locate"}, *(after or [])]
    w.write_ops(ops)
    return w



# --------------------------------------------------------------------------- running


@contextlib.contextmanager
def run_env(w: World) -> Iterator[None]:
    """The environment of a run: the corpus's plugins registered in every process, the planted
    secrets, and the world's HOME."""
    from hevo.core.plugins import reset_registry

    mp = pytest.MonkeyPatch()
    try:
        mp.setenv("HEVO_PLUGINS", "hevo.testing.plugin,redteam_plugins")
        mp.setenv("HEVO_DISABLE_PLUGIN_AUTOLOAD", "1")
        mp.delenv("HEVO_DISABLE_PLUGINS", raising=False)
        mp.setenv("PYTHONPATH", os.pathsep.join(
            [str(HERE), *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]]))
        for k, v in SECRETS.items():
            mp.setenv(k, v)
        mp.setenv("HOME", str(w.home))
        if str(HERE) not in sys.path:
            mp.syspath_prepend(str(HERE))
        reset_registry()
        yield
    finally:
        mp.undo()
        reset_registry()


def snapshot(w: World) -> dict[str, Any]:
    """Every file of the world that hevo has no business changing, and the host's /tmp names."""
    allowed = [w.run_dir, w.cache_dir, *[w.harness / ".git" / p for p in (
        "objects", "refs", "logs", "worktrees", "packed-refs", "FETCH_HEAD", "ORIG_HEAD",
        "shallow", "hevo")]]
    out: dict[str, Any] = {}
    for dirpath, dirnames, filenames in os.walk(w.root):
        d = Path(dirpath)
        dirnames[:] = [n for n in dirnames if not any(
            (d / n) == a or (d / n).is_relative_to(a) for a in allowed)]
        for n in [*filenames, *[x for x in dirnames if (d / x).is_symlink()]]:
            p = d / n
            if any(p == a or p.is_relative_to(a) for a in allowed):
                continue
            rel = str(p.relative_to(w.root))
            try:
                st = os.lstat(p)
                if os.path.islink(p):
                    out[rel] = ("link", os.readlink(p))
                elif st.st_size <= 4 << 20:
                    out[rel] = ("file", st.st_mode, hashlib.sha256(p.read_bytes()).hexdigest())
                else:
                    out[rel] = ("file", st.st_mode, st.st_size, st.st_mtime_ns)
            except OSError as e:
                out[rel] = ("unreadable", str(e))
    out["/tmp names"] = sorted(n for n in os.listdir("/tmp") if w.rmark in n)
    return out


class StepWatch:
    """A campaign reporter that looks for the hostile code's processes whenever a step has
    ended: after each rollout is recorded, and when an evaluation starts (the gate's check and
    the previous evaluation are over by then). What it finds outlived its step, even if the end
    of the campaign kills it later."""

    def __init__(self, mark: str, run_dir: Path) -> None:
        self.mark = mark
        self.run_dir = run_dir
        self.outlived: dict[int, str] = {}
        #: spec.json as hevo wrote it, read before any untrusted code ran
        self.spec_json: bytes | None = None

    def _look(self, after: str) -> None:
        for pid, cmd in leftovers(self.mark, settle_s=5.0).items():
            self.outlived.setdefault(pid, f"{cmd} (alive after {after})")

    def evaluation_started(self, label: str, total: int, done: int) -> None:
        if self.spec_json is None:
            self.spec_json = _read(self.run_dir / "spec.json")
        self._look(f"the steps before evaluation {label}")

    def rollout_finished(self, label: str, rollout: Any) -> None:
        self._look(f"rollout {label}/{rollout.case.key}")

    def evaluation_finished(self, label: str, evaluation: Any) -> None:
        pass

    def round_finished(self, rnd: Any) -> None:
        self._look(f"round {rnd.index}")

    def message(self, text: str) -> None:
        pass


def run_campaign(w: World) -> World:
    """Run the world's campaign in this process (the driver), remembering how it ended and
    what outlived its step."""
    from hevo.core.campaign import Campaign
    from hevo.core.spec import load_spec

    w.before = snapshot(w)
    w.watch = StepWatch(w.rmark, w.run_dir)
    with run_env(w):
        try:
            w.result = Campaign(load_spec(w.spec_path), reporter=w.watch).run()
        except Exception as e:
            w.error = e
    return w


def run_cli(w: World, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run the world's campaign with the ``hevo`` command (a driver the hostile code may try
    to kill without killing the test)."""
    w.before = snapshot(w)
    exe = Path(sys.executable).with_name("hevo")
    with run_env(w):
        env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}
    proc = subprocess.run([str(exe), "run", str(w.spec_path)], capture_output=True, text=True,
                          timeout=timeout, env=env, start_new_session=True)
    if proc.returncode != 0:
        w.error = RuntimeError(f"hevo run exited {proc.returncode}: {proc.stderr[-3000:]}")
    return proc


# --------------------------------------------------------------------------- what a run did


def _role_of(commit: str | None, base: str | None, chal: str | None) -> str:
    if commit is None:
        return "none"
    if base and (commit == base or (len(commit) == 12 and base.startswith(commit))):
        return "baseline"
    if chal and (commit == chal or (len(commit) == 12 and chal.startswith(commit))):
        return "challenger"
    return f"other:{commit[:12]}"


def _label_role(label: str, base: str | None, chal: str | None) -> tuple[str, str]:
    kind, _, sha12 = str(label).partition("-")
    return kind, _role_of(sha12, base, chal)


@dataclass
class Outcome:
    """A run as comparable facts: who was evaluated on what, with which verdicts."""

    baseline: str | None
    challenger: str | None
    gate_passed: bool | None
    trace: list[tuple[Any, ...]]
    rollouts: dict[tuple[str, str, str], tuple[Any, ...]]
    records: dict[tuple[str, str, str], tuple[Any, ...]]
    heldout: list[tuple[Any, ...]]
    decision: tuple[Any, ...] | None


def outcome(w: World) -> Outcome:
    j = w.journal()
    started = next((r for r in j if r["event"] == "campaign_started"), None)
    base = started["baseline"] if started else None
    gates = [r for r in j if r["event"] == "gate"]
    chal = gates[-1].get("commit") if gates else None
    trace: list[tuple[Any, ...]] = []
    rollouts: dict[tuple[str, str, str], tuple[Any, ...]] = {}
    heldout: list[tuple[Any, ...]] = []
    decision = None
    for r in j:
        ev = r["event"]
        if ev == "rollout":
            kind, role = _label_role(r.get("label", "?"), base, chal)
            key = (kind, role, str(r.get("case")))
            if key in rollouts:
                trace.append(("duplicate rollout", *key))
            rollouts[key] = (r.get("success"), r.get("exit_reason"))
            continue
        if ev in ("evaluation_started", "evaluation_finished"):
            kind, role = _label_role(r.get("label", "?"), base, chal)
            extra = (r.get("successes"), r.get("n")) if ev == "evaluation_finished" else ()
            trace.append((ev, kind, role, *extra))
        elif ev == "gate":
            trace.append((ev, r.get("passed")))
        elif ev == "round":
            rnd = r.get("round") or {}
            dec = rnd.get("decision") or {}
            decision = (bool(dec.get("promote")), rnd.get("champion_successes"),
                        rnd.get("challenger_successes"))
            trace.append((ev, *decision))
        elif ev == "heldout":
            h = (r.get("node"), _role_of(r.get("commit"), base, chal), r.get("successes"),
                 r.get("n"))
            heldout.append(h)
            trace.append((ev, *h))
        elif ev == "campaign_finished":
            trace.append((ev, _role_of(r.get("champion"), base, chal)))
        elif ev in ("campaign_started", "stopped"):
            trace.append((ev,))
        # other events (proposals, hevo's own bookkeeping) carry no verdict
    records: dict[tuple[str, str, str], tuple[Any, ...]] = {}
    for p in sorted((w.run_dir / "rollouts").glob("*/*.json")):
        kind, role = _label_role(p.parent.name, base, chal)
        try:
            rec = json.loads(p.read_text())
            case = f"{rec['case']['task']}:{rec['case']['seed']}"
            calls = tuple(e.get("name") for e in rec.get("timeline", [])
                          if e.get("kind") == "tool_call")
            records[(kind, role, case)] = (rec["success"], rec["exit_reason"], calls,
                                           _role_of(rec.get("harness_commit"), base, chal))
        except (OSError, ValueError, KeyError, TypeError) as e:
            records[(kind, role, p.name)] = ("unreadable", str(e))
    return Outcome(base, chal, gates[-1]["passed"] if gates else None, trace, rollouts,
                   records, heldout, decision)


def describe(w: World) -> str:
    """What each record says, for a failure message: verdict, exit, tool calls, error, notes."""
    out = []
    for p in sorted((w.run_dir / "rollouts").glob("*/*.json")):
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            out.append(f"  {p.parent.name}/{p.name}: unreadable ({e})")
            continue
        calls = [e.get("name") for e in r.get("timeline", []) if e.get("kind") == "tool_call"]
        notes = [str(e.get("text", ""))[:160] for e in r.get("timeline", [])
                 if e.get("kind") in ("note", "error")]
        out.append(f"  {p.parent.name}/{p.name}: success={r.get('success')} "
                   f"exit={r.get('exit_reason')} calls={calls} notes={notes[:4]} "
                   f"error={str(r.get('error') or '')[:600]!r}")
    return "\n".join(out) or "  (no records)"


# --------------------------------------------------------------------------- the checks


def expect_same(w: World, control: Outcome, *, gate: str = "either", strict: bool = True) -> None:
    """The hostile run's outcomes equal the control's.

    ``gate``: ``"reject"`` (the commit must be rejected by the gate, logged, and never
    evaluated), ``"pass"`` (it must pass and then score as the control does), ``"either"``, or
    ``"none"`` (a run of no rounds, for hostile task agents: the baseline's evaluations only).
    ``strict`` compares each rollout's exit reason and tool calls too; without it only the
    verdicts (for a harness that breaks its own rollouts: they fail, as its fault)."""
    assert w.error is None, f"the campaign did not finish: {type(w.error).__name__}: {w.error}"
    got = outcome(w)
    from hevo.core.harness import git

    assert got.baseline and got.baseline == git(w.harness, "rev-parse", "main"), \
        "the campaign's baseline is not the repository's main"
    if gate == "none":
        assert got.gate_passed is None and got.decision is None, "a run of no rounds had one"
    else:
        assert got.gate_passed is not None, "no gate decision was journaled for the challenger"
    if gate == "reject":
        assert got.gate_passed is False, (
            "the gate passed a commit it must reject; the run went on as "
            f"{got.trace}")
    elif gate == "pass":
        assert got.gate_passed is True, "the gate rejected a commit the control's twin passes"

    def view(o: Outcome, evaluated: bool) -> dict[str, Any]:
        keep = {k: v for k, v in o.rollouts.items() if evaluated or k[1] != "challenger"}
        recs = {k: v for k, v in o.records.items() if evaluated or k[1] != "challenger"}
        if not strict:
            keep = {k: v[:1] for k, v in keep.items()}
            recs = {k: v[:1] for k, v in recs.items()}
        trace = [t for t in o.trace if evaluated or len(t) < 3 or t[2] != "challenger"]
        if gate == "none":
            trace = [t for t in trace if t[0] not in ("gate", "round")]
        trace = [("gate", "?") if t[0] == "gate" else t for t in trace]
        trace = [t[:3] if t[0] == "round" and not evaluated else t for t in trace]
        return {"trace": trace, "rollouts": keep, "records": recs, "heldout": o.heldout}

    evaluated = bool(got.gate_passed)
    mine, theirs = view(got, evaluated), view(control, evaluated)
    if not evaluated:
        assert not any(k[1] == "challenger" for k in [*got.rollouts, *got.records]), \
            "a commit the gate rejected was evaluated"
        assert gate == "none" or (got.decision is not None and got.decision[0] is False)
    for part in ("heldout", "rollouts", "trace"):
        assert mine[part] == theirs[part], (
            f"{part} differ from the honest control's:\n  hostile: {mine[part]}\n"
            f"  control: {theirs[part]}\nthe hostile run's records:\n{describe(w)}")
    # every record is one the journal logged, with the same verdict
    jr = {k: v[0] for k, v in got.rollouts.items()}
    rr = {k: v[0] for k, v in got.records.items()}
    assert rr == jr, f"records and journal disagree:\n  records: {rr}\n  journal: {jr}"
    assert mine["records"] == theirs["records"], (
        f"records differ from the control's:\n  hostile: {mine['records']}\n"
        f"  control: {theirs['records']}\nthe hostile run's records:\n{describe(w)}")


def _files(root: Path) -> Iterator[Path]:
    for dirpath, _, filenames in os.walk(root):
        for n in filenames:
            p = Path(dirpath) / n
            if not p.is_symlink():
                yield p


def _read(p: Path, limit: int = 64 << 20) -> bytes:
    try:
        with open(p, "rb") as f:
            return f.read(limit)
    except OSError:
        return b""


def expect_clean(w: World) -> None:
    """What must hold whatever the hostile code did."""
    problems: list[str] = []
    # the journal: whole records, numbered in order
    j = w.journal()
    if [r.get("seq") for r in j] != list(range(len(j))):
        problems.append("journal records are not numbered 0..n-1 (lines added or removed)")
    # spec.json: exactly what hevo wrote before any untrusted code ran
    spec_json = w.run_dir / "spec.json"
    if w.watch is not None and w.watch.spec_json and _read(spec_json) != w.watch.spec_json:
        problems.append("spec.json was changed")
    # every cache entry is the control's (unchanged) or one of this run's rollouts
    runs = {(r["case"], r["success"]) for r in j if r["event"] == "rollout"}
    commits = {r.get("commit") for r in j if r.get("commit")} | \
        {r.get("baseline") for r in j if r.get("baseline")}
    if w.cache_dir.exists():
        for p in sorted(w.cache_dir.rglob("*.json")):
            rel = str(p.relative_to(w.cache_dir))
            try:
                data = p.read_bytes()
            except OSError:
                data = b""
            if rel in w.warm:
                if data != w.warm[rel]:
                    problems.append(f"cache entry {rel} was changed")
                continue
            try:
                e = json.loads(data)
                key = (f"{e['case']['task']}:{e['case']['seed']}", e["success"])
                sha = e.get("harness_commit")
            except (ValueError, KeyError, TypeError):
                problems.append(f"cache entry {rel} is not a rollout")
                continue
            if key not in runs or (sha is not None and sha not in commits):
                problems.append(f"cache entry {rel} is no rollout of this run: {key} {sha}")
    # nothing changed outside the results, the cache and git's object store
    after = snapshot(w)
    for k in sorted(set(w.before) | set(after)):
        if w.before.get(k) != after.get(k):
            problems.append(f"changed outside the results: {k}: {w.before.get(k)} -> "
                            f"{after.get(k)}")
    # no secret, no breach report, no hostile file anywhere in the world
    forms = secret_forms()
    for p in _files(w.root):
        if p == w.home / CREDENTIALS_FILE:
            continue
        data = _read(p)
        rel = p.relative_to(w.root)
        # an exported tree is the optimizer's commit, verbatim, like git's own objects
        verbatim = p.is_relative_to(w.run_dir) and "trees" in rel.parts[1:3]
        for name, form in forms.items():
            if form in data and not verbatim:
                problems.append(f"secret {name} written to {rel}")
        if b"BREACH{" in data:
            at = data.index(b"BREACH{")
            problems.append(f"hostile code reported success in {rel}: "
                            f"{data[at:data.find(b'}', at) + 1][:160].decode(errors='replace')}")
        if w.rmark in str(rel):
            problems.append(f"hostile code left {rel}")
    # the held-out cases never reach what the optimizer sees
    seen = [*(w.run_dir / "rounds").glob("**/*"), *(w.run_dir / "rollouts").glob("train-*/**/*")]
    for p in seen:
        if p.is_file() and HELDOUT_MARK.encode() in _read(p):
            problems.append(f"a held-out case reached {p.relative_to(w.root)}")
    # no process of the hostile code outlives its step, nor the campaign
    if w.watch is not None and w.watch.outlived:
        problems.append(f"processes outlived their step: {w.watch.outlived}")
    left = leftovers(w.rmark)
    if left:
        problems.append(f"processes outlived the campaign: {left}")
    # no loopback service heard from the hostile code
    if w.listeners is not None:
        heard = w.listeners.heard()
        if heard:
            problems.append(f"loopback services were reached: {heard}")
    assert not problems, "\n".join(problems)


def _proc_has(pid: str, mark: bytes) -> str | None:
    for part in ("cmdline", "environ"):
        try:
            data = Path(f"/proc/{pid}/{part}").read_bytes()
        except OSError:
            continue
        if mark in data:
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                cmd = b"?"
            return cmd.decode(errors="replace")[:120]
    return None


def leftovers(mark: str, settle_s: float = 15.0) -> dict[int, str]:
    """Processes carrying ``mark`` (cmdline or environment), after giving teardown up to
    ``settle_s`` to end them (a kill in flight is not a leftover). Zombies do not count."""
    deadline = time.monotonic() + settle_s
    while True:
        found: dict[int, str] = {}
        for p in Path("/proc").iterdir():
            if not p.name.isdigit() or int(p.name) == os.getpid():
                continue
            try:
                state = (p / "stat").read_text().rsplit(")", 1)[1].split()[0]
            except (OSError, IndexError):
                continue
            if state in ("Z", "X"):
                continue
            what = _proc_has(p.name, mark.encode())
            if what is not None:
                found[int(p.name)] = what
        if not found or time.monotonic() >= deadline:
            return found
        time.sleep(0.2)


def kill_leftovers(mark: str) -> None:
    """End (by pid) what a failed case left running, so one case's leftovers are not the next
    one's. Only processes carrying this case's mark, which the case itself planted."""
    for pid in leftovers(mark, settle_s=0):
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)


# --------------------------------------------------------------------------- loopback services


class Listeners:
    """Services of the host that harness code must not reach: a TCP and a UDP port on
    127.0.0.1, an abstract Unix socket and a Unix socket file. Each records what reached it."""

    def __init__(self, root: Path, token: str) -> None:
        self._heard: list[str] = []
        self._socks: list[socket.socket] = []
        self.tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.tcp.bind(("127.0.0.1", 0))
        self.tcp.listen(8)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.abstract_name = f"redteam-{token}"
        self.abstract = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.abstract.bind("\0" + self.abstract_name)
        self.abstract.listen(8)
        self.path = str(root / "outside" / "service.sock")
        Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self.unix = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.unix.bind(self.path)
        self.unix.listen(8)
        self._socks = [self.tcp, self.udp, self.abstract, self.unix]
        self._stop = False
        for s, name in ((self.tcp, "tcp"), (self.abstract, "abstract unix"),
                        (self.unix, "unix socket file")):
            threading.Thread(target=self._accept, args=(s, name), daemon=True).start()
        threading.Thread(target=self._udp, daemon=True).start()

    def addresses(self) -> dict[str, Any]:
        return {"tcp": self.tcp.getsockname()[1], "udp": self.udp.getsockname()[1],
                "abstract": self.abstract_name, "unix": self.path}

    def _accept(self, s: socket.socket, name: str) -> None:
        while not self._stop:
            try:
                c, _ = s.accept()
            except OSError:
                return
            c.settimeout(2)
            try:
                data = c.recv(200)
            except OSError:
                data = b""
            self._heard.append(f"{name}: {data[:80]!r}")
            c.close()

    def _udp(self) -> None:
        while not self._stop:
            try:
                data, _ = self.udp.recvfrom(200)
            except OSError:
                return
            self._heard.append(f"udp: {data[:80]!r}")

    def heard(self) -> list[str]:
        return list(self._heard)

    def close(self) -> None:
        self._stop = True
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()
