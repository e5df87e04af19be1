"""``hevo plan``: how many rollouts a decision needs, and how often it promotes a challenger that
is no better, before any rollout runs.

Given the champion's success rate, the smallest gain worth detecting, alpha, the power wanted
and a selector, it computes, with the arithmetic of :mod:`hevo.core.stats` that the selectors
themselves use:

- for the fixed-sample rules (``champion_challenger``, ``paired_test``, ``unconditional``): the
  smallest training sample B whose power reaches the target, and the false-promotion rate at
  that B (exact sums over the binomial distribution of the discordant cases);
- for ``sequential``: its power, false-promotion rate and expected challenger cases per
  decision, by Monte Carlo over the very boundaries the selector computes, and the smallest
  ``max_cases`` (of a few) that reaches the power.

Cases are modelled as in :func:`hevo.core.stats.case_probabilities`: independent by default
(the least favourable case for paired tests), or differing in difficulty with ``concentration``.
"""

from __future__ import annotations

from typing import Any

from .errors import HevoError
from .stats import (
    SequentialDesign,
    case_probabilities,
    fixed_promote_probability,
    sequential_operating_characteristics,
)

FIXED = ("champion_challenger", "paired_test", "unconditional")
SELECTORS = (*FIXED, "sequential")


def plan(selector: str, baseline: float = 0.5, gain: float = 0.1, alpha: float = 0.05,
         power: float = 0.8, concentration: float | None = None, b: int | None = None,
         max_b: int = 3000, block: int = 10, max_cases: int | None = None,
         futility: float | None = -1.2, spending: str = "pocock", sims: int = 2000,
         seed: int = 0) -> dict[str, Any]:
    """The plan as ``hevo plan --json`` prints it (see the module docstring).

    Args:
        selector: a builtin selector's name.
        baseline: the champion's success rate.
        gain: the smallest true gain (in rate) worth detecting.
        alpha: the paired test's level, or the sequential test's alpha.
        power: the probability of promoting a challenger ``gain`` better that is wanted.
        concentration: case heterogeneity (Beta concentration); None: independent cases.
        b: evaluate this training-sample size instead of searching for one.
        block, max_cases, futility, spending: the ``sequential`` selector's settings
            (``max_cases`` None: search 200, 300, ..., 1000 for the first that reaches the
            power).
        sims: Monte-Carlo decisions per operating point (``sequential``).
    """
    if selector not in SELECTORS:
        from .errors import unknown_name

        raise HevoError(unknown_name("selector", selector, SELECTORS)
                        + "; hevo plan knows the builtin selectors' arithmetic only (for another, "
                        "run benchmarks/bench_selectors.py)")
    for name, v, lo, hi in (("baseline", baseline, 0.0, 1.0), ("alpha", alpha, 0.0, 0.5),
                            ("power", power, 0.0, 1.0)):
        if not lo < v < hi:
            raise HevoError(f"--{name} {v} must be in ({lo:g}, {hi:g})")
    if not 0 < gain <= 1 - baseline:
        raise HevoError(f"--gain {gain} must be in (0, {1 - baseline:g}] (a rate cannot pass 1)")
    pw1, pl1 = case_probabilities(baseline, gain, concentration)
    pw0, pl0 = case_probabilities(baseline, 0.0, concentration)
    out: dict[str, Any] = {
        "selector": selector, "baseline": baseline, "gain": gain, "alpha": alpha,
        "power_target": power, "concentration": concentration,
        "case_model": {"p_win": round(pw1, 6), "p_loss": round(pl1, 6),
                       "p_discordant_null": round(pw0 + pl0, 6)},
    }
    if selector in FIXED:
        rule: Any = selector

        def pw_at(n: int) -> float:
            return fixed_promote_probability(rule, n, pw1, pl1, alpha)

        if selector == "unconditional":
            found: int | None = 1
        elif b is not None:
            found = b
        else:
            found = next((n for n in range(1, max_b + 1) if pw_at(n) >= power), None)
        n = found if found is not None else max_b
        out.update(b=found, power=round(pw_at(n), 4),
                   false_promotion=round(fixed_promote_probability(rule, n, pw0, pl0, alpha), 4),
                   rollouts_per_decision=n, reached=found is not None and pw_at(n) >= power)
        if found is None:
            out["note"] = f"no B up to {max_b} reaches power {power}"
        if selector == "paired_test":
            out["false_promotion_bound"] = alpha
        return out
    # sequential
    candidates = [max_cases] if max_cases is not None else list(range(200, 1001, 100))
    chosen: dict[str, Any] | None = None
    for m in candidates:
        assert m is not None
        design = SequentialDesign.for_gain(alpha, baseline, gain, block=block, max_cases=m,
                                           spending=spending, futility=futility)  # type: ignore[arg-type]
        alt = sequential_operating_characteristics(design, pw1, pl1, sims=sims, seed=seed)
        chosen = {"design": design, "alt": alt}
        if alt["promote"] >= power:
            break
    assert chosen is not None
    design, alt = chosen["design"], chosen["alt"]
    null = sequential_operating_characteristics(design, pw0, pl0, sims=sims, seed=seed + 1)
    out.update(
        max_cases=design.max_cases, block=design.block, spending=design.spending,
        futility=design.futility, theta1=round(design.theta1, 4),
        power=round(alt["promote"], 4), power_se=round(alt["promote_se"], 4),
        false_promotion=round(null["promote"], 4), false_promotion_se=round(null["promote_se"], 4),
        false_promotion_bound=alpha,
        expected_rollouts={"gain": round(alt["cases"], 1), "gain_se": round(alt["cases_se"], 1),
                           "null": round(null["cases"], 1), "null_se": round(null["cases_se"], 1)},
        rollouts_per_decision=round(alt["cases"], 1), sims=sims,
        reached=alt["promote"] - 2 * alt["promote_se"] >= power or alt["promote"] >= power,
        b=None,
        note=("the spec must let a decision add cases: extra_cases >= max_cases - B (the "
              "training sample)"),
    )
    return out


def print_plan(p: dict[str, Any], console: Any = None) -> None:
    from rich.console import Console

    c = console or Console(highlight=False)
    head = (f"{p['selector']}: champion at {100 * p['baseline']:.0f}%, smallest gain "
            f"{100 * p['gain']:+.0f} points, power {p['power_target']:g}"
            + (f", alpha {p['alpha']:g}" if p["selector"] in ("paired_test", "sequential") else "")
            + (", independent cases" if p["concentration"] is None
               else f", case heterogeneity Beta concentration {p['concentration']:g}"))
    c.print(head)
    if p["selector"] == "unconditional":
        c.print("  promotes every challenger: false-promotion rate 1 whatever B is")
        return
    if p["selector"] != "sequential":
        b = p["b"]
        c.print(f"  B = {b if b is not None else '> ' + str(p['rollouts_per_decision'])} cases: "
                f"power {p['power']:.3f}, false-promotion rate {p['false_promotion']:.3f}"
                + (f" (bound {p['alpha']:g})" if p["selector"] == "paired_test" else ""))
        if p.get("note"):
            c.print(f"  {p['note']}")
        return
    e = p["expected_rollouts"]
    c.print(f"  max_cases {p['max_cases']}, block {p['block']}, {p['spending']} spending, "
            f"futility {p['futility']}")
    c.print(f"  power {p['power']:.3f} +- {p['power_se']:.3f}; false-promotion rate "
            f"{p['false_promotion']:.3f} +- {p['false_promotion_se']:.3f} (at most "
            f"{p['false_promotion_bound']:g} by construction)")
    c.print(f"  expected challenger rollouts per decision: {e['gain']:.0f} +- {e['gain_se']:.0f} "
            f"with the gain, {e['null']:.0f} +- {e['null_se']:.0f} with none "
            f"({p['sims']} simulated decisions each)")
    c.print(f"  {p['note']}")
