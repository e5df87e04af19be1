"""``hevo report``: the paper's campaign table and the training-success-per-round plot.

One run: ``RUN_DIR/report/{report.md, training.png}``. Several runs overlay in one plot and one
table (an ablation: same campaign under two selectors, or several batch sizes). Every rate has
its 95% Wilson interval over the cases that ran; a challenger whose evaluation stopped early is
shown by what ran and the range its full score could have had, never as a score.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import HevoError
from .stats import at_or_below, wilson
from .status import fmt_result, load_status


def _rate(successes: int | None, n_run: int | None) -> dict[str, Any] | None:
    if successes is None or not n_run:
        return None
    lo, hi = wilson(successes, n_run)
    return {"rate": successes / n_run, "lo": lo, "hi": hi, "successes": successes, "n": n_run}


def summarize(st: dict[str, Any]) -> dict[str, Any]:
    rounds = st["rounds"]
    promoted = [r for r in rounds if r["promoted"]]
    final_round = promoted[-1]["round"] if promoted else 0
    base = st["baseline_result"]
    final_res = promoted[-1]["challenger"] if promoted else base
    held = st["heldout"]
    champ_held = next((h for h in held if h["node"] == "final champion"), None)
    base_held = next((h for h in held if h["node"] == "baseline"), None)
    if base_held is None and champ_held is not None and st["champion"] == st["baseline"]:
        base_held = champ_held  # no promotion: the baseline is the final champion
    held = [h for h in held if h["node"] != "baseline"]
    rates = [h["successes"] / h["n_run"] for h in held if h["n_run"]]

    def of(x: dict[str, Any] | None) -> dict[str, Any] | None:
        return _rate(x["successes"], x["n_run"]) if x else None

    # the paper's "22 of 30 challengers at or below the champion" (an early stop counts by
    # what it settled: :func:`hevo.core.stats.at_or_below`)
    verdicts = [at_or_below(r["challenger"]["successes"], r["challenger"]["n_run"],
                            r["challenger"]["n"], r["champion"]["successes"],
                            r["champion"]["n_run"])
                for r in rounds if r["challenger"] and r["champion"]]
    scored = [v for v in verdicts if v is not None]
    below = sum(scored)

    return {
        "name": st["name"], "selector": st["selector"], "b": st["b"] or 0, "rounds": len(rounds),
        "baseline": st["baseline_successes"],
        "final": final_res["successes"] if final_res else None,
        "train_baseline": of(base), "train_final": of(final_res),
        "final_round": final_round,
        "promotions": len(promoted),
        "heldout_final": of(champ_held), "heldout_baseline": of(base_held),
        "heldout_mean": sum(rates) / len(rates) if rates else None,
        "heldout_min": min(rates) if rates else None,
        "heldout_max": max(rates) if rates else None,
        "heldout_nodes": len(rates),
        "finished": st["finished"],
        "rollouts_run": st["rollouts_run"],
        "rollouts_saved": st["rollouts_saved"],
        "rollouts_cached": st["rollouts_cached"],
        "challengers_scored": len(scored),
        "challengers_at_or_below": below,
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _ci(x: dict[str, Any] | None) -> str:
    """``60% [50-69]`` (the rate and its 95% Wilson interval)."""
    if x is None:
        return "-"
    return f"{100 * x['rate']:.0f}% [{100 * x['lo']:.0f}-{100 * x['hi']:.0f}]"


def table_rows(summaries: list[dict[str, Any]]) -> list[list[str]]:
    rows = []
    for s in summaries:
        rnd = f" (R{s['final_round']})" if s["final_round"] else ""
        train = (f"{_ci(s['train_baseline'])} -> {_ci(s['train_final'])}{rnd}"
                 if s["train_baseline"] is not None else "-")
        node = ("-" if s["heldout_mean"] is None else
                f"{_pct(s['heldout_mean'])} ({_pct(s['heldout_min'])}-{_pct(s['heldout_max'])}, "
                f"{s['heldout_nodes']} nodes)")
        rows.append([s["name"], s["selector"] or "", str(s["b"]), train,
                     f"{s['promotions']} of {s['rounds']}", _ci(s["heldout_baseline"]),
                     _ci(s["heldout_final"]), node,
                     f"{s['challengers_at_or_below']} of {s['challengers_scored']}"])
    return rows


def at_or_below_line(summaries: list[dict[str, Any]]) -> str | None:
    """Over several campaigns: how many of their challengers were at or below the champion
    they met, with its 95% Wilson interval (None for fewer than two campaigns)."""
    n = sum(s["challengers_scored"] for s in summaries)
    if len(summaries) < 2 or not n:
        return None
    k = sum(s["challengers_at_or_below"] for s in summaries)
    lo, hi = wilson(k, n)
    return (f"Over these {len(summaries)} campaigns, {k} of {n} challengers were at or below the "
            f"champion they met: {100 * k / n:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}] (95% Wilson; "
            "pooled across campaigns, which treats their rounds as independent).")


HEADER = ["campaign", "selector", "B", "training success baseline -> final champion [95% CI]",
          "promotions", "held-out baseline [95% CI]", "held-out final champion [95% CI]",
          "held-out node mean (range)", "challengers at or below the champion"]


SHORT_HEADER = ["campaign", "selector", "B", "train: baseline -> champion", "promotions",
                "held-out baseline", "held-out champion", "held-out nodes: mean (range)",
                "challengers <= champion"]


def _paired(p: dict[str, Any] | None) -> str:
    if not p:
        return "-"
    lo, hi = p["ci95"]
    return (f"{p['wins']}-{p['losses']} of {p['n']}: {100 * p['difference']:+.0f} pts "
            f"[{100 * lo:+.0f}, {100 * hi:+.0f}], p={p['p_one_sided']:.3g}")


def markdown(statuses: list[dict[str, Any]], plot_name: str) -> str:
    sums = [summarize(s) for s in statuses]
    lines = ["# hevo report", "",
             "Rates are successes over the cases that ran, with 95% Wilson intervals. A "
             "challenger stopped early shows what ran (`k/m of n run`).", "",
             "| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(sums)]
    pooled = at_or_below_line(sums)
    if pooled:
        lines += ["", pooled]
    lines += ["", "| campaign | rollouts run | from the cache | saved by early stopping |",
              "|---|---|---|---|"]
    lines += [f"| {s['name']} | {s['rollouts_run']} | {s['rollouts_cached']} | "
              f"{s['rollouts_saved']} |" for s in sums]
    lines += ["", f"![training success per round]({plot_name})", ""]
    for st in statuses:
        lines += [f"## {st['name']} ({st['selector']})", "",
                  "| round | challenger | champion | challenger | paired: wins-losses, "
                  "difference [95% CI], sign-test p | decision | change |",
                  "|---|---|---|---|---|---|---|",
                  f"| 0 | baseline `{(st['baseline'] or '')[:10]}` | "
                  f"{fmt_result(st['baseline_result'])} | | | | |"]
        for r in st["rounds"]:
            dec = "promoted" if r["promoted"] else ("gate" if r["challenger_commit"] is None
                                                    else "rejected")
            extra = f" (+{r['extra_cases']} cases)" if r["extra_cases"] else ""
            lines.append(f"| {r['round']} | `{(r['challenger_commit'] or '-')[:10]}` | "
                         f"{fmt_result(r['champion'])} | {fmt_result(r['challenger'])} | "
                         f"{_paired(r['paired'])} | {dec}{extra}: {r['reason']} | "
                         f"{r['summary'][:90]} |")
        for h in st["heldout"]:
            lo, hi = h["ci95"]
            lines.append(f"\nheld-out {h['node']} `{h['commit'][:10]}`: "
                         f"{h['successes']}/{h['n_run']} ({100 * lo:.0f}-{100 * hi:.0f}%)")
        lines.append("")
    return "\n".join(lines)


def plot(statuses: list[dict[str, Any]], out: Path) -> None:
    """Training success per round: the champion's line with its 95% band, promoted challengers
    as triangles and rejected ones as crosses (with 95% bars), the baseline dotted. A
    challenger stopped early is a bar over the scores its full evaluation could have had, with
    no marker: nothing ran that would give it a score. Unconditional runs draw the chain of
    accepted revisions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    any_early = False
    for i, st in enumerate(statuses):
        col = colors[i % len(colors)]
        base = st["baseline_result"]
        if base is None or not base["n_run"]:
            continue
        cur = base
        xs, ys, los, his = [0], [100 * cur["successes"] / cur["n_run"]], [], []
        los.append(100 * cur["ci95"][0])
        his.append(100 * cur["ci95"][1])
        for r in st["rounds"]:
            if r["promoted"] and r["challenger"] is not None and r["challenger"]["n_run"]:
                cur = r["challenger"]
            xs.append(r["round"])
            ys.append(100 * cur["successes"] / cur["n_run"])
            los.append(100 * cur["ci95"][0])
            his.append(100 * cur["ci95"][1])
        label = f"{st['name']} ({st['selector']}, B={st['b']})"
        ax.step(xs, ys, where="post", color=col, lw=2, label=label)
        ax.fill_between(xs, los, his, step="post", color=col, alpha=0.12, lw=0)
        ax.axhline(ys[0], color=col, ls=":", lw=1)
        for r in st["rounds"]:
            ch = r["challenger"]
            if ch is None or not ch["n"]:
                continue
            x = r["round"]
            if ch["n_run"] < ch["n"]:
                # stopped early: the full score lies somewhere in [what ran, what ran + unrun]
                any_early = True
                lo = 100 * ch["successes"] / ch["n"]
                hi = 100 * (ch["successes"] + ch["n"] - ch["n_run"]) / ch["n"]
                ax.bar(x, max(hi - lo, 0.8), bottom=lo, width=0.32, color=col, alpha=0.18,
                       edgecolor=col, linewidth=0.8, hatch="///", zorder=2)
                continue
            y = 100 * ch["successes"] / ch["n_run"]
            ax.errorbar([x], [y], yerr=[[y - 100 * ch["ci95"][0]], [100 * ch["ci95"][1] - y]],
                        fmt="^" if r["promoted"] else "x", ms=7 if r["promoted"] else 6,
                        color=col, alpha=0.85 if r["promoted"] else 0.6, elinewidth=0.8,
                        capsize=2, zorder=3)
    ax.scatter([], [], marker="^", color="k", label="promoted challenger (95% CI)")
    ax.scatter([], [], marker="x", color="k", label="rejected challenger (95% CI)")
    if any_early:
        ax.bar([], [], color="k", alpha=0.18, edgecolor="k", hatch="///",
               label="rejected, stopped early: range of its possible full score")
    ax.plot([], [], ls=":", color="k", label="baseline")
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
    t = Table(*SHORT_HEADER, title="hevo report (95% Wilson intervals)")
    for row in table_rows([summarize(s) for s in statuses]):
        t.add_row(*row)
    c = Console(highlight=False, width=None if Console().is_terminal else 140)
    c.print(t)
    c.print(f"wrote {out / 'report.md'} and {out / 'training.png'}")
    return out
