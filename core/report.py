"""``hevo report``: the paper's campaign table and the training-success-per-round plot.

One run: ``RUN_DIR/report/{report.md, training.png}``. Several runs overlay in one plot and one
table (an ablation: same campaign under two selectors, or several batch sizes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import HevoError
from .status import load_status


def summarize(st: dict[str, Any]) -> dict[str, Any]:
    b = st["b"] or 0
    base = st["baseline_successes"]
    rounds = st["rounds"]
    promoted = [r for r in rounds if r["promoted"]]
    final_round = promoted[-1]["round"] if promoted else 0
    final = promoted[-1]["challenger_successes"] if promoted else base
    held = st["heldout"]
    champ_held = next((h for h in held if h["node"] == "final champion"), None)
    base_held = next((h for h in held if h["node"] == "baseline"), None)
    if base_held is None and champ_held is not None and st["champion"] == st["baseline"]:
        base_held = champ_held  # no promotion: the baseline is the final champion
    held = [h for h in held if h["node"] != "baseline"]
    rates = [h["successes"] / h["n"] for h in held if h["n"]]
    return {
        "name": st["name"], "selector": st["selector"], "b": b, "rounds": len(rounds),
        "baseline": base, "final": final, "final_round": final_round,
        "promotions": len(promoted),
        "heldout_final": (champ_held["successes"] / champ_held["n"]) if champ_held else None,
        "heldout_baseline": (base_held["successes"] / base_held["n"]) if base_held else None,
        "heldout_mean": sum(rates) / len(rates) if rates else None,
        "heldout_min": min(rates) if rates else None,
        "heldout_max": max(rates) if rates else None,
        "heldout_nodes": len(rates),
        "finished": st["finished"],
        "rollouts_run": st["rollouts_run"],
        "rollouts_saved": st["rollouts_saved"],
        "rollouts_cached": st["rollouts_cached"],
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def table_rows(summaries: list[dict[str, Any]]) -> list[list[str]]:
    rows = []
    for s in summaries:
        b = s["b"] or 1
        rnd = f" (R{s['final_round']})" if s["final_round"] else ""
        train = (f"{_pct(s['baseline'] / b)} -> {_pct(s['final'] / b)}"
                 f"{rnd}"
                 if s["baseline"] is not None else "-")
        node = ("-" if s["heldout_mean"] is None else
                f"{_pct(s['heldout_mean'])} ({_pct(s['heldout_min'])}-{_pct(s['heldout_max'])}, "
                f"{s['heldout_nodes']} nodes)")
        rows.append([s["name"], s["selector"] or "", str(s["b"]), train,
                     f"{s['promotions']} of {s['rounds']}", _pct(s["heldout_baseline"]),
                     _pct(s["heldout_final"]), node])
    return rows


HEADER = ["campaign", "selector", "B", "training success baseline -> final champion",
          "promotions", "held-out baseline", "held-out final champion",
          "held-out node mean (range)"]


SHORT_HEADER = ["campaign", "selector", "B", "train: baseline -> champion", "promotions",
                "held-out baseline", "held-out champion", "held-out nodes: mean (range)"]


def markdown(statuses: list[dict[str, Any]], plot_name: str) -> str:
    sums = [summarize(s) for s in statuses]
    lines = ["# hevo report", "", "| " + " | ".join(HEADER) + " |",
             "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(sums)]
    lines += ["", "| campaign | rollouts run | from the cache | saved by early stopping |",
              "|---|---|---|---|"]
    lines += [f"| {s['name']} | {s['rollouts_run']} | {s['rollouts_cached']} | "
              f"{s['rollouts_saved']} |" for s in sums]
    lines += ["", f"![training success per round]({plot_name})", ""]
    for st in statuses:
        lines += [f"## {st['name']} ({st['selector']})", "",
                  "| round | challenger | champion | challenger | decision | change |",
                  "|---|---|---|---|---|---|",
                  f"| 0 | baseline `{(st['baseline'] or '')[:10]}` | {st['baseline_successes']} "
                  "| | | |"]
        for r in st["rounds"]:
            dec = "promoted" if r["promoted"] else ("gate" if r["challenger"] is None
                                                    else "rejected")
            lines.append(f"| {r['round']} | `{(r['challenger'] or '-')[:10]}` | "
                         f"{r['champion_successes']} | "
                         f"{'-' if r['challenger_successes'] is None else r['challenger_successes']}"
                         f" | {dec}: {r['reason']} | {r['summary'][:90]} |")
        for h in st["heldout"]:
            lines.append(f"\nheld-out {h['node']} `{h['commit'][:10]}`: "
                         f"{h['successes']}/{h['n']}")
        lines.append("")
    return "\n".join(lines)


def plot(statuses: list[dict[str, Any]], out: Path) -> None:
    """Training success per round: champion line, promoted challengers as triangles, rejected
    as crosses, the baseline dotted. Unconditional runs draw the chain of accepted revisions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, st in enumerate(statuses):
        col = colors[i % len(colors)]
        b = st["b"] or 1
        base = st["baseline_successes"]
        if base is None:
            continue
        xs, ys = [0], [100 * base / b]
        cur = base
        for r in st["rounds"]:
            if r["promoted"] and r["challenger_successes"] is not None:
                cur = r["challenger_successes"]
            xs.append(r["round"])
            ys.append(100 * cur / b)
        label = f"{st['name']} ({st['selector']}, B={st['b']})"
        ax.step(xs, ys, where="post", color=col, lw=2, label=label)
        ax.axhline(100 * base / b, color=col, ls=":", lw=1)
        pr = [(r["round"], 100 * r["challenger_successes"] / b) for r in st["rounds"]
              if r["promoted"] and r["challenger_successes"] is not None]
        rj = [(r["round"], 100 * r["challenger_successes"] / b) for r in st["rounds"]
              if not r["promoted"] and r["challenger_successes"] is not None
              and not r.get("saved")]
        # stopped early: the count is a lower bound; the full count lay between it and the
        # champion's (it could no longer beat it), drawn as a range
        early = [(r["round"], 100 * r["challenger_successes"] / b,
                  100 * (r["challenger_successes"] + r["saved"]) / b, 100 * r["champion_successes"] / b)
                 for r in st["rounds"] if not r["promoted"] and r.get("saved")]
        for x, lo, hi, champ in early:
            ax.vlines(x, lo, min(hi, champ), color=col, alpha=0.5, lw=1.5)
            ax.scatter([x], [lo], marker="x", s=40, color=col, alpha=0.7, zorder=3)
        if pr:
            ax.scatter([x for x, _ in pr], [y for _, y in pr], marker="^", s=60, color=col,
                       zorder=3)
        if rj:
            ax.scatter([x for x, _ in rj], [y for _, y in rj], marker="x", s=40, color=col,
                       alpha=0.7, zorder=3)
    ax.scatter([], [], marker="^", color="k", label="promoted challenger")
    ax.scatter([], [], marker="x", color="k", label="rejected challenger")
    if any(r.get("saved") for st in statuses for r in st["rounds"]):
        ax.vlines([], [], [], color="k", alpha=0.5, label="rejected, stopped early: possible range")
    ax.plot([], [], ls=":", color="k", label="baseline")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("round")
    ax.set_ylabel("training success (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)


def report(run_dirs: list[Path], out: Path | None = None) -> Path:
    from rich.console import Console
    from rich.table import Table

    statuses = []
    for d in run_dirs:
        st = load_status(d)
        if st["baseline_successes"] is None:
            raise HevoError(f"{d}: the baseline evaluation has not finished yet; nothing to "
                            "report (run the spec to continue it)")
        statuses.append(st)
    if out is None:
        out = run_dirs[0] / "report" if len(run_dirs) == 1 else Path("report")
    out.mkdir(parents=True, exist_ok=True)
    plot(statuses, out / "training.png")
    (out / "report.md").write_text(markdown(statuses, "training.png"))
    t = Table(*SHORT_HEADER, title="hevo report")
    for row in table_rows([summarize(s) for s in statuses]):
        t.add_row(*row)
    c = Console(highlight=False, width=None if Console().is_terminal else 140)
    c.print(t)
    c.print(f"wrote {out / 'report.md'} and {out / 'training.png'}")
    return out
