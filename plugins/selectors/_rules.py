"""The fixed-sample rules: ``unconditional``, ``champion_challenger`` and ``paired_test``.

Each decides on what ran. When the challenger stopped early, the verdict is given only if it
holds for every outcome the unrun cases could have had, and the reason says how many did not
run; otherwise :class:`~hevo.core.Undecidable` is raised (the loop never asks then, since
``settled()`` said no).
"""

from __future__ import annotations

from hevo.core import (
    Decision,
    Evaluation,
    Pairing,
    PluginConfig,
    Selector,
    SelectorContext,
    Undecidable,
    pair_evaluations,
)
from hevo.core.stats import sign_test_p
from pydantic import Field

__all__ = ["ChampionChallenger", "PairedTest", "Unconditional", "paired_counts", "sign_test_p"]


def paired_counts(champion: Evaluation, challenger: Evaluation) -> tuple[int, int]:
    """(challenger-only successes, champion-only successes) over the cases both ran."""
    ch, mine = champion.results(), challenger.results()
    wins = sum(ok and not ch[k] for k, ok in mine.items() if k in ch)
    losses = sum(ch[k] and not ok for k, ok in mine.items() if k in ch)
    return wins, losses


def _complete_champion(p: Pairing) -> None:
    # the fixed-sample rules compare totals over every planned case: the champion needs them all
    missing = p.champion_unrun()
    if missing:
        raise Undecidable(f"the champion has no outcome for {len(missing)} planned case(s) "
                          f"({missing[0].key}): it must be evaluated on every planned case")


def _partial(champion: Evaluation, partial: Evaluation) -> Pairing:
    """Pair a partial evaluation with the champion. An evaluation that does not list its planned
    cases (the loop before evaluations carried them) is taken to plan the champion's."""
    if not partial.planned:
        partial = Evaluation(harness_commit=partial.harness_commit, case_set=partial.case_set,
                             rollouts=partial.rollouts, planned=champion.planned_cases)
    return pair_evaluations(champion, partial)


class Unconditional(Selector):
    """Every challenger becomes the next base (the paper's ablation)."""

    name = "unconditional"

    def decide(self, champion: Evaluation, challenger: Evaluation,
               context: SelectorContext | None = None) -> Decision:
        p = pair_evaluations(champion, challenger)
        s = sum(p.champion.values())
        s2 = sum(p.challenger.values())
        return Decision(
            promote=True,
            reason=f"unconditional acceptance ({s2} vs {s} successes)",
            statistic={"champion": s, "challenger": s2},
        )


class ChampionChallenger(Selector):
    """Promote iff the challenger has strictly more successes on the same cases."""

    name = "champion_challenger"

    def decide(self, champion: Evaluation, challenger: Evaluation,
               context: SelectorContext | None = None) -> Decision:
        p = pair_evaluations(champion, challenger)
        _complete_champion(p)
        n = len(p.cases)
        s = sum(p.champion.values())
        s2 = sum(p.challenger.values())
        left = len(p.unrun)
        stat: dict[str, float] = {"champion": s, "challenger": s2, "delta": s2 - s, "n": n,
                                  "n_run": n - left}
        if not left:
            if s2 > s:
                reason = f"challenger {s2}/{n} > champion {s}/{n}"
            elif s2 == s:
                reason = f"tie at {s}/{n}: a challenger must strictly beat the champion"
            else:
                reason = f"regression: challenger {s2}/{n} < champion {s}/{n}"
            return Decision(promote=s2 > s, reason=reason, statistic=stat)
        stat["unrun"] = left
        stat["challenger_max"] = s2 + left
        if s2 > s:
            return Decision(promote=True, statistic=stat, reason=(
                f"challenger {s2}/{n - left} run > champion {s}/{n} whatever the {left} unrun "
                "case(s) give"))
        if s2 + left <= s:
            return Decision(promote=False, statistic=stat, reason=(
                f"challenger {s2}/{n - left} run: at most {s2 + left}/{n} with the {left} unrun "
                f"case(s), cannot strictly beat champion {s}/{n}"))
        raise Undecidable(f"champion_challenger: challenger {s2}/{n - left} run, champion {s}/{n}"
                          f": the {left} unrun case(s) decide")

    def settled(self, champion: Evaluation, partial: Evaluation,
                context: SelectorContext | None = None) -> bool:
        p = _partial(champion, partial)
        if p.champion_unrun():
            return False
        s, s2 = sum(p.champion.values()), sum(p.challenger.values())
        # can no longer strictly beat it, or already strictly beats it whatever comes
        return s2 + len(p.unrun) <= s or s2 > s


class PairedTest(Selector):
    """Promote iff the challenger's wins on discordant cases are significant under an exact
    one-sided McNemar (sign) test at ``alpha``."""

    name = "paired_test"

    class Config(PluginConfig):
        alpha: float = Field(0.05, gt=0, lt=1, description="Significance level of the one-sided "
                             "exact sign test on discordant cases.")

    config: Config

    def decide(self, champion: Evaluation, challenger: Evaluation,
               context: SelectorContext | None = None) -> Decision:
        p = pair_evaluations(champion, challenger)
        _complete_champion(p)
        c = p.counts
        wins, losses = c.wins, c.losses
        pv = sign_test_p(wins, losses)
        alpha = self.config.alpha
        stat: dict[str, float] = {"wins": wins, "losses": losses, "p": pv, "alpha": alpha,
                                  "champion": sum(p.champion.values()),
                                  "challenger": sum(p.challenger.values()),
                                  "n": len(p.cases), "n_run": c.n}
        left = len(p.unrun)
        if not left:
            promote = wins + losses > 0 and pv <= alpha
            reason = (f"{wins} challenger-only vs {losses} champion-only successes: one-sided "
                      f"sign test p={pv:.4g} {'<=' if promote else '>'} alpha={alpha}")
            return Decision(promote=promote, reason=reason, statistic=stat)
        best = sign_test_p(wins + p.could_win, losses)
        worst = sign_test_p(wins, losses + p.could_lose)
        stat.update(unrun=left, p_best=best, p_worst=worst)
        if best > alpha:
            return Decision(promote=False, statistic=stat, reason=(
                f"{wins} challenger-only vs {losses} champion-only successes on {c.n} run: even "
                f"if the {left} unrun case(s) all went the challenger's way, p={best:.4g} > "
                f"alpha={alpha}"))
        if wins + losses > 0 and worst <= alpha:
            return Decision(promote=True, statistic=stat, reason=(
                f"{wins} challenger-only vs {losses} champion-only successes on {c.n} run: p <= "
                f"{worst:.4g} <= alpha={alpha} whatever the {left} unrun case(s) give"))
        raise Undecidable(f"paired_test: {wins} vs {losses} on {c.n} run; the {left} unrun "
                          "case(s) decide")

    def settled(self, champion: Evaluation, partial: Evaluation,
                context: SelectorContext | None = None) -> bool:
        p = _partial(champion, partial)
        if p.champion_unrun():
            return False
        c = p.counts
        best = sign_test_p(c.wins + p.could_win, c.losses)
        worst = sign_test_p(c.wins, c.losses + p.could_lose)
        alpha = self.config.alpha
        return best > alpha or (c.wins + c.losses > 0 and worst <= alpha)
