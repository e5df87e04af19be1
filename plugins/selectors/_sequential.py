"""``sequential``: a group-sequential paired sign test that adds cases only while it is open.

The challenger races the champion on paired cases, a block at a time, in an order that depends
on no outcome (the training sample's tasks interleaved, then new seeds of the training tasks
that the selector asks the loop for). After each block it looks at the discordant cases (one
harness solved it, the other did not) and promotes, keeps the champion, or asks for the next
block. The arithmetic is :class:`hevo.core.stats.SequentialDesign`: Lan-DeMets error spending
with exact binomial boundaries given the discordant counts, and a non-binding futility rule on
Wald's likelihood ratio, so a challenger that is no better is promoted with probability at most
``alpha`` per decision whatever the cases are like.

With ``scope: campaign`` the ``alpha`` is for the whole campaign: each decision gets what is
left divided by the rounds left (a union bound over the rounds, Bonferroni style), so the
probability that any promotion of the campaign is false is at most ``alpha``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

from hevo.core import (
    Case,
    Decision,
    Evaluation,
    PluginConfig,
    Selector,
    SelectorContext,
    Undecidable,
    interleave_by_task,
    pair_evaluations,
)
from hevo.core.stats import Look, SequentialDesign, sequential_looks
from pydantic import Field

__all__ = ["Sequential"]


class Sequential(Selector):
    """Promote when a group-sequential sign test on the paired cases says the challenger is
    better; stop as soon as the verdict is settled; add cases only while it is open."""

    name = "sequential"

    class Config(PluginConfig):
        alpha: float = Field(0.05, gt=0, lt=0.5, description="Largest probability of promoting "
                             "a challenger that is no better than the champion: per decision, "
                             "or per campaign with scope: campaign.")
        scope: Literal["decision", "campaign"] = Field(
            "decision", description="`decision`: alpha holds for each decision; `campaign`: for "
            "all the campaign's promotions together (each decision gets the alpha left divided "
            "by the rounds left).")
        baseline: float = Field(0.5, gt=0, lt=1, description="Success rate the design assumes "
                                "for the champion (sets the alternative the futility rule "
                                "tests against).")
        min_gain: float = Field(0.1, gt=0, lt=1, description="Smallest gain in success rate "
                                "worth detecting; the design alternative assumes independent "
                                "cases, the least favourable case.")
        block: int = Field(10, ge=1, le=10000, description="Paired cases per look; the loop "
                           "runs this many challenger rollouts between two looks.")
        max_cases: int = Field(400, ge=1, le=1_000_000, description="Most paired cases in one "
                               "decision (never fewer than the training sample; beyond it only "
                               "as far as the spec's extra-case bound allows); the last look "
                               "spends the alpha left.")
        spending: Literal["pocock", "obrien_fleming", "linear"] = Field(
            "pocock", description="Alpha-spending function over the looks (Lan-DeMets): "
            "pocock spends early (fewer rollouts when the challenger is better), "
            "obrien_fleming late.")
        futility: float | None = Field(
            -1.2, le=0, description="Keep the champion once the log likelihood ratio of the "
            "design alternative against 'no better' is at or below this (non-binding: it never "
            "raises the false-promotion rate); null: never stop for futility.")

    config: Config

    # ------------------------------------------------------------------ design
    def alpha_for(self, context: SelectorContext | None) -> float:
        """This decision's alpha: the config's, or with ``scope: campaign`` the alpha the earlier
        decisions of the campaign left, divided by the rounds left including this one."""
        a = self.config.alpha
        if self.config.scope == "decision" or not isinstance(context, SelectorContext):
            return a
        spent = sum(float(r.decision.statistic.get("alpha", 0.0)) for r in context.history
                    if r.decision is not None and r.challenger is not None
                    and "looks" in r.decision.statistic)
        return max(0.0, a - spent) / (context.rounds_left + 1)

    def design(self, context: SelectorContext | None, planned: int) -> SequentialDesign:
        """The design of a decision whose evaluation plans ``planned`` cases now."""
        c = self.config
        ctx = context if isinstance(context, SelectorContext) else None
        base = ctx.base_cases if ctx is not None and ctx.base_cases else planned
        # fixed before any outcome: the training sample, extended only as far as the spec lets
        reach = base + (ctx.extra_cases_max if ctx is not None else 0)
        n_max = max(base, min(c.max_cases, reach))
        return SequentialDesign.for_gain(max(1e-12, self.alpha_for(ctx)), c.baseline,
                                         c.min_gain, block=c.block, max_cases=n_max,
                                         spending=c.spending, futility=c.futility)

    # ------------------------------------------------------------------ the contract
    def order(self, champion: Evaluation, cases: Sequence[Case],
              context: SelectorContext | None = None) -> list[Case]:
        # the looks see cases in this order: it must not depend on any outcome
        return interleave_by_task(cases)

    def block(self, context: SelectorContext | None = None) -> int | None:
        return self.config.block

    def _analyse(self, champion: Evaluation, challenger: Evaluation,
                 context: SelectorContext | None) -> tuple[SequentialDesign, list[Look], int, int]:
        p = pair_evaluations(champion, challenger)
        design = self.design(context, len(p.cases))
        points = [k for k in design.look_points() if k <= len(p.cases)]
        looks = p.looks(points)
        return design, sequential_looks(design, looks) if looks else [], len(p.cases), len(p.unrun)

    def settled(self, champion: Evaluation, partial: Evaluation,
                context: SelectorContext | None = None) -> bool:
        if not partial.planned:  # the loop before evaluations carried their plan
            partial = Evaluation(harness_commit=partial.harness_commit,
                                 case_set=partial.case_set, rollouts=partial.rollouts,
                                 planned=champion.planned_cases)
        _, looks, _, _ = self._analyse(champion, partial, context)
        return bool(looks) and looks[-1].verdict != "open"

    def decide(self, champion: Evaluation, challenger: Evaluation,
               context: SelectorContext | None = None) -> Decision:
        design, looks, planned, unrun = self._analyse(champion, challenger, context)
        ctx = context if isinstance(context, SelectorContext) else None
        last = looks[-1] if looks else None
        stat: dict[str, float] = {"alpha": design.alpha, "looks": len(looks),
                                  "max_cases": design.max_cases, "n": planned,
                                  "n_run": planned - unrun}
        if last is not None:
            stat.update(cases=last.cases, discordant=last.discordant, wins=last.wins,
                        losses=last.discordant - last.wins, threshold=last.threshold,
                        alpha_spent=round(last.spent, 6), llr=round(last.llr, 4))
        if last is not None and last.verdict != "open":
            head = (f"look {len(looks)} after {last.cases} paired cases: {last.wins} "
                    f"challenger-only vs {last.discordant - last.wins} champion-only successes")
            if last.verdict == "promote":
                reason = (f"{head} >= boundary {last.threshold} (alpha {design.alpha:.3g}, "
                          f"{last.spent:.3g} spent): promoted")
            elif last.cases >= design.max_cases:
                reason = (f"{head} < boundary {last.threshold} at the last look "
                          f"({design.max_cases} cases): kept")
            else:
                reason = (f"{head}: likelihood ratio for a {self.config.min_gain:g} gain down "
                          f"to {math.exp(last.llr):.3g} (futility): kept")
            if planned - unrun > last.cases:
                reason += f"; decided at {last.cases} of {planned - unrun} cases run"
            return Decision(promote=last.verdict == "promote", reason=reason, statistic=stat)
        # open: every planned case ran and the test wants more
        if unrun:
            raise Undecidable(f"sequential: the test is open after {last.cases if last else 0} "
                              f"cases and {unrun} planned case(s) have not run")
        nxt = next((k for k in design.look_points() if k > planned), None)
        if ctx is not None and nxt is not None and ctx.extra_cases_left >= 1:
            k = min(nxt - planned, ctx.extra_cases_left)
            return ctx.request_cases(k, reason=(
                f"open after {planned} paired cases ({last.wins if last else 0} vs "
                f"{(last.discordant - last.wins) if last else 0} discordant): {k} more"),
                statistic=stat)
        # nowhere to go (no context, or the spec's bound reached): the plan was the last look
        raise Undecidable(f"sequential: open after {planned} cases and no more may be added "
                          f"(max {design.max_cases})")
