from __future__ import annotations

from math import comb

from hevo.core import Decision, Evaluation, PluginConfig, Selector
from pydantic import Field


def _check_same_cases(champion: Evaluation, challenger: Evaluation) -> None:
    a, b = set(champion.by_case()), set(challenger.by_case())
    if a != b:
        raise ValueError(f"champion and challenger were evaluated on different cases "
                         f"({len(a ^ b)} differ): a selector compares the same cases")


def paired_counts(champion: Evaluation, challenger: Evaluation) -> tuple[int, int]:
    """(challenger-only successes, champion-only successes) over the cases both ran."""
    ch = champion.by_case()
    wins = losses = 0
    for key, r in challenger.by_case().items():
        c = ch.get(key)
        if c is None:
            continue
        wins += r.success and not c.success
        losses += c.success and not r.success
    return wins, losses


def sign_test_p(wins: int, losses: int) -> float:
    """Exact one-sided sign (McNemar) test: P(X >= wins), X ~ Binomial(wins + losses, 1/2)."""
    n = wins + losses
    if n == 0:
        return 1.0
    return float(sum(comb(n, k) for k in range(wins, n + 1)) / 2**n)


class Unconditional(Selector):
    """Every challenger becomes the next base (the paper's ablation)."""

    name = "unconditional"

    def decide(self, champion: Evaluation, challenger: Evaluation) -> Decision:
        _check_same_cases(champion, challenger)
        return Decision(
            promote=True,
            reason=f"unconditional acceptance ({challenger.successes} vs "
                   f"{champion.successes} successes)",
            statistic={"champion": champion.successes, "challenger": challenger.successes},
        )


class ChampionChallenger(Selector):
    """Promote iff the challenger has strictly more successes on the same cases."""

    name = "champion_challenger"

    def decide(self, champion: Evaluation, challenger: Evaluation) -> Decision:
        _check_same_cases(champion, challenger)
        s, s2 = champion.successes, challenger.successes
        if s2 > s:
            reason = f"challenger {s2}/{challenger.n} > champion {s}/{champion.n}"
        elif s2 == s:
            reason = f"tie at {s}/{champion.n}: a challenger must strictly beat the champion"
        else:
            reason = f"regression: challenger {s2}/{challenger.n} < champion {s}/{champion.n}"
        return Decision(promote=s2 > s, reason=reason,
                        statistic={"champion": s, "challenger": s2, "delta": s2 - s})

    def settled(self, champion: Evaluation, partial: Evaluation, remaining: int) -> bool:
        # can no longer strictly beat it, or already strictly beats it whatever comes
        return (partial.successes + remaining <= champion.successes
                or partial.successes > champion.successes)


class PairedTest(Selector):
    """Promote iff the challenger's wins on discordant cases are significant under an exact
    one-sided McNemar (sign) test at ``alpha``."""

    name = "paired_test"

    class Config(PluginConfig):
        alpha: float = Field(0.05, gt=0, lt=1, description="Significance level of the one-sided "
                             "exact sign test on discordant cases.")

    config: Config

    def decide(self, champion: Evaluation, challenger: Evaluation) -> Decision:
        _check_same_cases(champion, challenger)
        wins, losses = paired_counts(champion, challenger)
        p = sign_test_p(wins, losses)
        alpha = self.config.alpha
        promote = wins + losses > 0 and p <= alpha
        reason = (f"{wins} challenger-only vs {losses} champion-only successes: one-sided sign "
                  f"test p={p:.4g} {'<=' if promote else '>'} alpha={alpha}")
        return Decision(promote=promote, reason=reason,
                        statistic={"wins": wins, "losses": losses, "p": p, "alpha": alpha,
                                   "champion": champion.successes,
                                   "challenger": challenger.successes})

    def settled(self, champion: Evaluation, partial: Evaluation, remaining: int) -> bool:
        wins, losses = paired_counts(champion, partial)
        done = set(partial.by_case())
        left = [r for k, r in champion.by_case().items() if k not in done]
        could_win = sum(not r.success for r in left)
        could_lose = sum(r.success for r in left)
        best = sign_test_p(wins + could_win, losses)
        worst = sign_test_p(wins, losses + could_lose)
        alpha = self.config.alpha
        return best > alpha or (wins + losses > 0 and worst <= alpha)
