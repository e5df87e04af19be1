"""What the gate's harness tests cost, now that they call the tools in a harness host of their own.

    .venv/bin/python benchmarks/bench_gate.py [--repeats 5] [--json] [--out FILE]

Three measurements on the shipped baseline harness, interleaved repeat by repeat so a busy
machine slows them alike (medians and minima of wall time):

- ``pytest_inprocess_s``: pytest on a copy of the baseline whose tests import ``tools.py`` into
  their own process, as they did before the gate kept the code out of the tests' process
  (``tests/test_harness_tools.py`` at commit ``PREVIOUS``, the last one of that kind);
- ``pytest_host_s``: pytest on a copy of the baseline as shipped (the tools built and called
  through ``hevo.testing.harness``, a harness host started on the tree);
- ``gate_s``: ``hevo.core.gate.check`` of an honest one-line commit to ``tools.py`` on a fresh
  ``hevo init`` repository, in the sandbox (bubblewrap when it works here): the load check,
  the tests' view, the gate's own harness host and pytest.

``host_over_inprocess`` is the ratio of the two pytest medians.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from importlib.resources import files
from pathlib import Path
from typing import Any

#: the last commit whose baseline tests imported tools.py in their own process
PREVIOUS = "ccba63f"
TEST_FILE = "harnesses/baseline/tests/test_harness_tools.py"


def _pytest(root: Path) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                           "--rootdir", str(root), str(root / "tests")], cwd=root,
                          capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"pytest failed in {root}:\n{proc.stdout[-3000:]}")
    return wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    from hevo.core import sandbox
    from hevo.core.gate import check
    from hevo.core.harness import HarnessRepo, Workspace, init_harness
    from hevo.core.spec import GateSection

    repo_root = Path(__file__).resolve().parents[1]
    old_tests = subprocess.run(["git", "-C", str(repo_root), "show", f"{PREVIOUS}:{TEST_FILE}"],
                               capture_output=True, text=True, check=True).stdout
    baseline = Path(str(files("hevo.harnesses") / "baseline"))
    work = Path(tempfile.mkdtemp(prefix="hevo-bench-gate-"))
    ignore = shutil.ignore_patterns("__pycache__")
    inproc, host = work / "inprocess", work / "host"
    shutil.copytree(baseline, inproc, ignore=ignore)
    shutil.copytree(baseline, host, ignore=ignore)
    (inproc / "tests" / "test_harness_tools.py").write_text(old_tests)

    try:
        sandbox.check_available("bwrap")
        policy, mode = sandbox.policy_from_spec({"mode": "bwrap"}), "bwrap"
    except Exception:
        policy, mode = sandbox.policy_from_spec({"mode": "off"}), "off"
    init_harness(work / "repo", "baseline")
    repo = HarnessRepo(work / "repo", "bench")
    champion = repo.resolve("HEAD")

    def gate(i: int) -> float:
        ws = Workspace.create(repo, champion, work / f"ws{i}")
        t = ws.path / "tools.py"
        t.write_text(t.read_text() + f"# restated {i}\n")
        ws.git("add", "-A")
        ws.git("commit", "-q", "-m", f"restated {i}")
        t0 = time.perf_counter()
        res = check(repo, champion, ws.head(), ("tests",), gate_cfg=GateSection(),
                    sandbox=policy, exports_root=work / "exports")
        wall = time.perf_counter() - t0
        if not res.passed:
            raise SystemExit(f"the honest commit failed the gate: {res.reasons}")
        return wall

    walls: dict[str, list[float]] = {"pytest_inprocess_s": [], "pytest_host_s": [], "gate_s": []}
    for i in range(args.repeats):
        order = [("pytest_inprocess_s", lambda: _pytest(inproc)),
                 ("pytest_host_s", lambda: _pytest(host)), ("gate_s", lambda i=i: gate(i))]
        if i % 2:
            order.reverse()
        for name, fn in order:
            walls[name].append(fn())
        print(f"repeat {i + 1}/{args.repeats}: "
              + ", ".join(f"{k} {v[-1]:.2f}" for k, v in walls.items()), file=sys.stderr)
    shutil.rmtree(work, ignore_errors=True)

    out: dict[str, Any] = {"repeats": args.repeats, "sandbox": mode, "previous": PREVIOUS}
    for k, v in walls.items():
        out[k] = {"median": round(statistics.median(v), 3), "min": round(min(v), 3),
                  "all": [round(x, 3) for x in v]}
    out["host_over_inprocess"] = round(
        out["pytest_host_s"]["median"] / out["pytest_inprocess_s"]["median"], 3)
    try:
        with open("/proc/loadavg") as f:
            out["loadavg"] = f.read().split()[:3]
    except OSError:
        pass
    text = json.dumps(out, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    if args.json or not args.out:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
