"""Wall time of the ``hevo`` console script's start-up: ``hevo --help`` and ``hevo plugins``.

    .venv/bin/python benchmarks/bench_cli.py [--repeat 10]

Prints the median and the spread of each, and which heavy modules ``--help`` imports. A number
to watch, not a test: the tests assert behaviour only.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _time(cmd: list[str], repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(cmd, capture_output=True, check=True)
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=10)
    a = ap.parse_args()
    exe = str(Path(sys.executable).with_name("hevo"))
    probe = ("import sys\nfrom hevo.core.cli import main\ntry:\n    main(['--help'])\n"
             "except SystemExit:\n    pass\nprint(sorted(m for m in ('pydantic', 'pluggy', "
             "'numpy', 'rich', 'yaml') if m in sys.modules))")
    heavy = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True
                           ).stdout.strip().splitlines()[-1]
    result = {"python -c pass": _time([sys.executable, "-c", "pass"], a.repeat),
              "hevo --help": _time([exe, "--help"], a.repeat),
              "hevo plugins": _time([exe, "plugins"], a.repeat)}
    for name, ts in result.items():
        print(f"{name:16s} median {statistics.median(ts) * 1000:7.1f} ms  "
              f"min {min(ts) * 1000:7.1f}  max {max(ts) * 1000:7.1f}  (n={len(ts)})")
    print(f"modules --help imports: {heavy}")
    print(json.dumps({k: round(statistics.median(v), 4) for k, v in result.items()}))


if __name__ == "__main__":
    main()
