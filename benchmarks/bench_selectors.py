"""Simulated promotion decisions of every installed selector: false-promotion rate, power and
challenger rollouts per decision, each with its Monte-Carlo error, over a grid of training
sample sizes B and true gains.

    .venv/bin/python benchmarks/bench_selectors.py [--json] [--sims 2000] [--b 20,50,100,300]
        [--gain 0,0.1] [--p 0.5] [--concentration 5] [--block 10] [--selectors a,b]
        [--mode driver|complete] [--plot docs/selection.png] [--seed 0]

Cases are heterogeneous: each simulated decision draws, for every case, a success probability
``q ~ Beta(p k, (1 - p) k)`` (``k`` = ``--concentration``, 5 by default: cases differ in
difficulty by about +-0.2 around ``p``); the champion solves it with probability ``q``, the
challenger with ``clip(q + gain, 0, 1)``, independently. ``gain <= 0`` measures false
promotions, ``gain > 0`` power.

Every decision goes through the selector's own API and, in ``--mode driver`` (the default),
through the loop's :func:`hevo.core.selection.run_decision`: its blocks of ``--block`` cases
(the executor's width), ``early_stop`` on, and the extra cases a selector asks for (new seeds of
the training tasks, for both harnesses; the spec bound is ``--extra``, by default enough for the
``sequential`` selector's ``max_cases``). Rollouts counted are the challenger's (a promoted
challenger's evaluation is completed on the training sample, as the loop does), and the
champion's extra ones. ``--mode complete`` decides on complete evaluations of the B cases
with no early stopping and no extra cases (one ``decide`` per decision: fast enough for 20,000
decisions per cell on a small machine; the verdicts of the fixed-sample rules are the same by
the property tests of tests/plugins/selectors/test_early_stopping.py).

For the builtin fixed-sample rules the exact promotion probability under the same case model
(hevo.core.stats.fixed_promote_probability, no simulation) is printed beside the estimate.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from types import SimpleNamespace
from typing import Any

import numpy as np


def _selectors(names: list[str] | None) -> list[Any]:
    from hevo.core.plugins import registry

    reg = registry()
    out = []
    for name in names or reg.names("selector"):
        cls = reg.get("selector", name)
        required = [n for n, f in cls.Config.model_fields.items() if f.is_required()]
        if required:
            print(f"# skipped {name}: its Config needs {', '.join(required)}", file=sys.stderr)
            continue
        out.append(cls(cls.Config()))
    return out


class Cell:
    """The simulated worlds of one (B, gain) cell, shared by every selector (common random
    numbers: selectors are compared on the same draws)."""

    def __init__(self, b: int, gain: float, p: float, kappa: float | None, sims: int,
                 extra: int, seed: int) -> None:
        from hevo.core import Case
        from hevo.core.selection import ExtraCases

        tasks = 10 if b >= 10 else b
        self.base = [Case(task=f"task{j % tasks}", seed=j // tasks) for j in range(b)]
        self.extras = ExtraCases(self.base)
        self.universe = [*self.base, *self.extras.get(0, extra)]
        self.index = {c.key: j for j, c in enumerate(self.universe)}
        rng = np.random.default_rng([seed, b, round(gain * 1000) + 1000])
        n = len(self.universe)
        if kappa is None:
            q = np.full((sims, n), p)
        else:
            q = rng.beta(p * kappa, (1 - p) * kappa, size=(sims, n))
        self.x1 = rng.random((sims, n)) < q
        self.x2 = rng.random((sims, n)) < np.clip(q + gain, 0.0, 1.0)
        self.b, self.gain, self.extra = b, gain, extra
        self._ro: dict[tuple[str, int, bool], Any] = {}

    def rollout(self, commit: str, j: int, ok: bool) -> Any:
        from hevo.core import ExitReason, Rollout

        key = (commit, j, ok)
        r = self._ro.get(key)
        if r is None:
            r = self._ro[key] = Rollout.model_construct(
                case=self.universe[j], harness_commit=commit, agent="sim", success=ok,
                exit_reason=ExitReason.done)
        return r


A, B = "a" * 40, "b" * 40


def _decide_driver(sel: Any, cell: Cell, s: int, block: int) -> tuple[bool, int, int, float]:
    from hevo.core import Evaluation
    from hevo.core.selection import BlockResult, run_decision, selector_context

    x = {A: cell.x1[s], B: cell.x2[s]}
    champ = Evaluation.model_construct(
        harness_commit=A, case_set="train", planned=tuple(cell.base), stop="complete",
        rollouts=tuple(cell.rollout(A, j, bool(x[A][j])) for j in range(cell.b)))

    def run_block(requests: Any) -> Any:
        return BlockResult({r.label: tuple(cell.rollout(r.commit, cell.index[c.key],
                                                        bool(x[r.commit][cell.index[c.key]]))
                                           for c in r.cases) for r in requests})

    spec = SimpleNamespace(rounds=1, seed=0, extra_cases=cell.extra)
    out = run_decision(sel, champ, cell.base, B, run_block, champion_label="c",
                       challenger_label="h", context=selector_context(spec, 1, [], cell.b),
                       early_stop=True, default_block=block, extra=cell.extras)
    assert out.decision is not None
    at = out.decision.statistic.get("cases", out.challenger.n_run)
    return (out.decision.promote, out.challenger.n_run, len(out.extra_cases), float(at))


def _decide_complete(sel: Any, cell: Cell, s: int) -> tuple[bool, int, int, float]:
    from hevo.core import Evaluation
    from hevo.core.selection import call_decide

    plan = tuple(cell.base)
    a = Evaluation.model_construct(harness_commit=A, case_set="train", planned=plan,
                                   stop="complete", rollouts=tuple(
                                       cell.rollout(A, j, bool(cell.x1[s, j]))
                                       for j in range(cell.b)))
    b = Evaluation.model_construct(harness_commit=B, case_set="train", planned=plan,
                                   stop="complete", rollouts=tuple(
                                       cell.rollout(B, j, bool(cell.x2[s, j]))
                                       for j in range(cell.b)))
    d = call_decide(sel, a, b, None)
    return (d.promote, cell.b, 0, float(d.statistic.get("cases", cell.b)))


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def _exact(sel: Any, b: int, gain: float, p: float, kappa: float | None) -> float | None:
    from hevo.core.stats import case_probabilities, fixed_promote_probability

    if sel.name not in ("champion_challenger", "paired_test", "unconditional"):
        return None
    pw, pl = case_probabilities(p, gain, kappa)
    alpha = getattr(sel.config, "alpha", 0.05)
    return fixed_promote_probability(sel.name, b, pw, pl, alpha)


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    sels = _selectors(args.selectors.split(",") if args.selectors else None)
    rows = []
    for b in [int(x) for x in args.b.split(",")]:
        for gain in [float(x) for x in args.gain.split(",")]:
            extra = args.extra
            if extra is None:  # enough for the longest sequential design installed
                extra = max([0, *[getattr(s.config, "max_cases", 0) - b for s in sels]])
            if args.mode == "complete":
                extra = 0
            cell = Cell(b, gain, args.p, args.concentration, args.sims, extra, args.seed)
            for sel in sels:
                t0 = time.process_time()
                res = np.array([(_decide_driver(sel, cell, s, args.block) if args.mode == "driver"
                                 else _decide_complete(sel, cell, s))
                                for s in range(args.sims)], dtype=float)
                promote, rollouts, extras, at = res.T
                exact = _exact(sel, b, gain, args.p, args.concentration)
                row = {
                    "selector": sel.name, "config": sel.config.model_dump(mode="json"),
                    "b": b, "gain": gain, "p": args.p, "concentration": args.concentration,
                    "mode": args.mode, "block": args.block, "extra_bound": extra,
                    "sims": args.sims,
                    "promote": round(float(promote.mean()), 4), "promote_se": round(_se(promote), 4),
                    "measures": "false_promotion" if gain <= 0 else "power",
                    "exact": None if exact is None else round(exact, 4),
                    "challenger_rollouts": round(float(rollouts.mean()), 1),
                    "challenger_rollouts_se": round(_se(rollouts), 1),
                    "cases_at_decision": round(float(at.mean()), 1),
                    "champion_extra_rollouts": round(float(extras.mean()), 1),
                    "cpu_s": round(time.process_time() - t0, 1),
                }
                rows.append(row)
                ex = "" if exact is None else f" (exact {exact:.3f})"
                print(f"{sel.name:20s} B={b:<4d} gain={gain:+.2f} "
                      f"{row['measures']:15s} {row['promote']:.3f} +- {row['promote_se']:.3f}"
                      f"{ex}; challenger rollouts {row['challenger_rollouts']:.1f} +- "
                      f"{row['challenger_rollouts_se']:.1f} (decided at "
                      f"{row['cases_at_decision']:.0f}), champion extra "
                      f"{row['champion_extra_rollouts']:.1f}  [{row['cpu_s']} cpu s]",
                      file=sys.stderr if args.json else sys.stdout, flush=True)
    return rows


def plot(rows: list[dict[str, Any]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sels = list(dict.fromkeys(r["selector"] for r in rows))
    gains = sorted({r["gain"] for r in rows if r["gain"] > 0})
    g = 0.1 if 0.1 in gains else (gains[-1] if gains else 0.0)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4), dpi=120)
    for i, name in enumerate(sels):
        col = f"C{i}"
        null = sorted((r for r in rows if r["selector"] == name and r["gain"] <= 0),
                      key=lambda r: r["b"])
        if null:
            a1.errorbar([r["b"] for r in null], [r["promote"] for r in null],
                        yerr=[2 * r["promote_se"] for r in null], marker="o", color=col,
                        label=name, capsize=3)
        alt = sorted((r for r in rows if r["selector"] == name and r["gain"] == g),
                     key=lambda r: r["b"])
        if alt:
            a2.errorbar([r["challenger_rollouts"] for r in alt], [r["promote"] for r in alt],
                        xerr=[2 * r["challenger_rollouts_se"] for r in alt],
                        yerr=[2 * r["promote_se"] for r in alt], marker="o", color=col,
                        label=name, capsize=3)
            for r in alt:
                if r["promote"] < 0.999:  # the always-promoting rules would pile labels at 1
                    a2.annotate(f"B={r['b']}", (r["challenger_rollouts"], r["promote"]),
                                textcoords="offset points", xytext=(4, -10), fontsize=7,
                                color=col)
    a1.axhline(0.05, color="k", ls=":", lw=1)
    bs = sorted({r["b"] for r in rows})
    a1.set_xscale("log")
    a1.set_xticks(bs, [str(b) for b in bs])
    a1.minorticks_off()
    a1.set_xlabel("training sample B (cases)")
    a1.set_ylabel("false-promotion rate (challenger no better)")
    a1.set_ylim(-0.02, 1.02)
    a1.grid(alpha=0.3)
    a1.legend(fontsize=7)
    a2.axhline(0.8, color="k", ls=":", lw=1)
    a2.axvline(180, color="k", ls=":", lw=1)
    a2.set_xlabel("challenger rollouts per decision (mean)")
    a2.set_ylabel(f"power (true gain {g:+.2f})")
    a2.set_ylim(-0.02, 1.02)
    a2.grid(alpha=0.3)
    r0 = rows[0]
    fig.suptitle(f"{r0['sims']} simulated decisions per point, p={r0['p']}, heterogeneous cases "
                 f"(Beta concentration {r0['concentration']}), bars: 2 MC standard errors",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="one JSON document on stdout")
    ap.add_argument("--sims", type=int, default=2000, help="simulated decisions per cell")
    ap.add_argument("--b", default="20,50,100,300", help="training sample sizes B")
    ap.add_argument("--gain", default="0,0.1", help="true gains of the challenger")
    ap.add_argument("--p", type=float, default=0.5, help="champion's mean success rate")
    ap.add_argument("--concentration", type=float, default=5.0,
                    help="Beta concentration of the cases' success probabilities (0: none)")
    ap.add_argument("--block", type=int, default=10, help="cases per block (executor width)")
    ap.add_argument("--extra", type=int, default=None, help="extra cases a decision may add")
    ap.add_argument("--selectors", default=None, help="comma-separated (default: all installed)")
    ap.add_argument("--mode", choices=["driver", "complete"], default="driver")
    ap.add_argument("--plot", default=None, help="write the figure here (PNG)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--from-json", default=None,
                    help="re-plot (with --plot) the rows of an earlier --json run instead")
    args = ap.parse_args()
    if args.from_json:
        with open(args.from_json) as f:
            rows = json.load(f)["rows"]
        if args.plot:
            plot(rows, args.plot)
        return
    if args.concentration == 0:
        args.concentration = None
    rows = run(args)
    if args.plot:
        plot(rows, args.plot)
    if args.json:
        print(json.dumps({"rows": rows, "args": vars(args)}, indent=1))


if __name__ == "__main__":
    main()
