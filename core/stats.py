"""The statistics behind every rate and promotion decision hevo shows.

One module, so that ``hevo status``, ``hevo report``, ``hevo eval``, ``hevo plan``, the selectors
and the benchmark all use the same arithmetic:

- :func:`wilson`: the Wilson score interval for one success rate (Wilson 1927; recommended over
  the normal "Wald" interval by Brown, Cai & DasGupta 2001, *Statistical Science* 16:101).
- :func:`sign_test_p`: the exact one-sided sign test on the discordant cases of a paired
  comparison, i.e. the exact McNemar test (McNemar 1947, *Psychometrika* 12:153): under "the
  challenger is no better on any case", a case that one harness solves and the other does not is
  the challenger's with probability at most 1/2.
- :func:`paired_difference_ci`: Newcombe's score interval for the difference of two success
  rates measured on the same cases (Newcombe 1998, *Statistics in Medicine* 17:2635, method 10),
  and :func:`clopper_pearson` (exact) for the challenger's share of the discordant cases.
- :class:`SequentialDesign` and :func:`sequential_looks`: a group-sequential sign test on the
  discordant cases with an error-spending efficacy boundary (Lan & DeMets 1983, *Biometrika*
  70:659) computed exactly, look by look, from the binomial distribution of the wins given the
  discordant counts seen so far (the exact conditional approach for discrete data of Jennison &
  Turnbull 2000, *Group Sequential Methods*, ch. 12), and a non-binding futility rule on Wald's
  sequential probability ratio (Wald 1945). The false-promotion probability of a decision is at
  most ``alpha`` by construction (see :func:`sequential_looks`).
- :func:`case_probabilities`, :func:`fixed_promote_probability`: the exact operating
  characteristics of the fixed-sample rules under a model of heterogeneous cases, for
  ``hevo plan`` and the benchmark.

Only the standard library is needed, except by the sequential boundaries and their Monte-Carlo
planner, which use numpy (a core dependency) when called.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from statistics import NormalDist
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "Interval",
    "Look",
    "PairedCounts",
    "SequentialDesign",
    "at_or_below",
    "binom_sf_half",
    "case_probabilities",
    "clopper_pearson",
    "fixed_promote_probability",
    "format_rate",
    "paired_difference_ci",
    "paired_from_outcomes",
    "rate_summary",
    "sequential_looks",
    "sequential_operating_characteristics",
    "sign_test_critical",
    "sign_test_p",
    "sign_test_two_sided_p",
    "wilson",
]


class Interval(NamedTuple):
    """A confidence interval ``[lo, hi]`` (a tuple, so ``lo, hi = ...`` works)."""

    lo: float
    hi: float

    def as_list(self, digits: int = 4) -> list[float]:
        return [round(self.lo, digits), round(self.hi, digits)]


def _z(level: float) -> float:
    if not 0 < level < 1:
        raise ValueError(f"confidence level {level} must be in (0, 1)")
    return NormalDist().inv_cdf(0.5 + level / 2)


# --------------------------------------------------------------------------- one rate


def wilson(successes: int, n: int, level: float = 0.95) -> Interval:
    """Wilson score interval for ``successes`` of ``n`` binary outcomes; ``(0, 1)`` when n = 0.

    Unlike ``p +- z sqrt(p(1-p)/n)`` it never leaves [0, 1] and keeps close to its nominal
    coverage at small n and at rates near 0 or 1 (0/20 gives [0, 0.161], not [0, 0]).
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"{successes} successes of {n} is not a count")
    if n == 0:
        return Interval(0.0, 1.0)
    z = _z(level)
    p = successes / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if successes == 0 else max(0.0, mid - half)
    hi = 1.0 if successes == n else min(1.0, mid + half)
    return Interval(lo, hi)


def rate_summary(successes: int, n_run: int, n: int | None = None, level: float = 0.95
                 ) -> dict[str, Any]:
    """The JSON object status and report show for one evaluation: ``n`` (cases planned),
    ``n_run`` (cases with an outcome), ``successes``, ``rate`` (None when nothing ran) and
    ``ci95`` (Wilson, over the cases that ran)."""
    return {"n": n_run if n is None else n, "n_run": n_run, "successes": successes,
            "rate": round(successes / n_run, 4) if n_run else None,
            "ci95": wilson(successes, n_run, level).as_list()}


def format_rate(successes: int, n_run: int, n: int | None = None) -> str:
    """``12/20 (39-80%)``; ``3/8 of 20 run (14-69%)`` when fewer cases ran than were planned.
    The one way a rate is printed (status, report, ``hevo eval`` grids)."""
    lo, hi = wilson(successes, n_run)
    span = f"({100 * lo:.0f}-{100 * hi:.0f}%)"
    if n is not None and n_run < n:
        return f"{successes}/{n_run} of {n} run {span}"
    return f"{successes}/{n_run} {span}"


# --------------------------------------------------------------------------- binomial tails


def at_or_below(successes: int, ran: int, planned: int, champion_successes: int,
                champion_ran: int) -> bool | None:
    """Whether a challenger scored at or below the champion it met (the paper's "22 of 30
    challengers at or below the champion"), comparing success rates, exactly.

    A challenger that ran all ``planned`` cases is compared by its rate. One stopped early is
    never scored by what ran (the cases it ran first are not a sample): it is at or below when
    even its best possible full score, every unrun case a success, is; above when even its worst
    one is above; otherwise (not settled) None.
    """
    if champion_ran <= 0 or planned <= 0 or ran <= 0:
        return None
    champ = Fraction(champion_successes, champion_ran)
    if ran >= planned:
        return Fraction(successes, ran) <= champ
    if Fraction(successes + planned - ran, planned) <= champ:
        return True
    if Fraction(successes, planned) > champ:
        return False
    return None


def binom_sf_half(k: int, n: int) -> float:
    """``P(X >= k)`` for ``X ~ Binomial(n, 1/2)``, exact (integer arithmetic, one rounding)."""
    if k <= 0:
        return 1.0
    if k > n:
        return 0.0
    return _sf_half(k, n)


@lru_cache(maxsize=65536)
def _sf_half(k: int, n: int) -> float:
    # one integer sum and one division: correctly rounded however large n is
    return float(sum(math.comb(n, j) for j in range(k, n + 1)) / 2**n)


def _log_pmf(k: int, n: int, p: float) -> float:
    if p <= 0.0:
        return 0.0 if k == 0 else -math.inf
    if p >= 1.0:
        return 0.0 if k == n else -math.inf
    return (math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)
            + k * math.log(p) + (n - k) * math.log1p(-p))


def _binom_cdf(k: int, n: int, p: float) -> float:
    """``P(X <= k)``, X ~ Binomial(n, p)."""
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    return min(1.0, math.fsum(math.exp(_log_pmf(j, n, p)) for j in range(k + 1)))


def clopper_pearson(k: int, n: int, level: float = 0.95) -> Interval:
    """The exact (Clopper & Pearson 1934) interval for a binomial proportion: it covers the true
    proportion with probability at least ``level`` for every n and proportion."""
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"{k} of {n} is not a count")
    if n == 0:
        return Interval(0.0, 1.0)
    a = (1 - level) / 2

    def solve(f: Any, target: float) -> float:
        lo, hi = 0.0, 1.0
        for _ in range(60):  # bisection to ~1e-18; f is monotone decreasing in p
            mid = (lo + hi) / 2
            if f(mid) > target:
                lo = mid
            else:
                hi = mid
        return (lo + hi) / 2

    # the lower bound of k of n is one minus the upper bound of n - k of n
    lo = 0.0 if k == 0 else 1 - solve(lambda q: _binom_cdf(n - k, n, q), a)
    hi = 1.0 if k == n else solve(lambda p: _binom_cdf(k, n, p), a)
    return Interval(lo, hi)


# --------------------------------------------------------------------------- paired tests


def sign_test_p(wins: int, losses: int) -> float:
    """Exact one-sided sign (McNemar) test: ``P(X >= wins)``, ``X ~ Binomial(wins + losses,
    1/2)``; 1.0 when no case is discordant. ``wins``: cases only the challenger solved;
    ``losses``: cases only the champion solved."""
    if wins < 0 or losses < 0:
        raise ValueError("wins and losses are counts")
    return binom_sf_half(wins, wins + losses) if wins + losses else 1.0


def sign_test_two_sided_p(wins: int, losses: int) -> float:
    """Exact two-sided McNemar test: twice the smaller tail, at most 1."""
    n = wins + losses
    if n == 0:
        return 1.0
    return min(1.0, 2 * binom_sf_half(max(wins, losses), n))


@lru_cache(maxsize=8192)
def sign_test_critical(discordant: int, alpha: float) -> int:
    """The fewest wins among ``discordant`` cases that the one-sided exact sign test at level
    ``alpha`` calls significant (``discordant + 1`` when none is)."""
    lo, hi = 0, discordant + 1  # sf is decreasing in k: binary search the first k with sf<=alpha
    if discordant == 0:
        return 1
    while lo < hi:
        mid = (lo + hi) // 2
        if binom_sf_half(mid, discordant) <= alpha:
            hi = mid
        else:
            lo = mid + 1
    return lo


@dataclass(frozen=True)
class PairedCounts:
    """Outcomes of two harnesses on the same cases."""

    both: int      #: both solved it
    wins: int      #: only the challenger solved it
    losses: int    #: only the champion solved it
    neither: int   #: neither solved it

    @property
    def n(self) -> int:
        return self.both + self.wins + self.losses + self.neither

    @property
    def discordant(self) -> int:
        return self.wins + self.losses

    @property
    def difference(self) -> float:
        """Challenger rate minus champion rate on these cases."""
        return (self.wins - self.losses) / self.n if self.n else 0.0

    def summary(self, level: float = 0.95) -> dict[str, Any]:
        """What status and report show for the comparison: the counts, the difference with
        Newcombe's interval, and the exact one-sided sign-test p."""
        return {"n": self.n, "wins": self.wins, "losses": self.losses,
                "difference": round(self.difference, 4),
                "ci95": paired_difference_ci(self, level).as_list(),
                "p_one_sided": round(sign_test_p(self.wins, self.losses), 6)}


def paired_from_outcomes(champion: dict[str, bool], challenger: dict[str, bool]) -> PairedCounts:
    """Pair two harnesses' outcomes (case key -> success) on the cases both have."""
    both = wins = losses = neither = 0
    for key, ok in challenger.items():
        if key not in champion:
            continue
        c = champion[key]
        both += ok and c
        wins += ok and not c
        losses += c and not ok
        neither += not ok and not c
    return PairedCounts(both, wins, losses, neither)


def paired_difference_ci(c: PairedCounts, level: float = 0.95) -> Interval:
    """Newcombe's (1998, method 10) score interval for ``challenger rate - champion rate`` on
    the same cases: Wilson intervals of the two rates combined with the observed correlation of
    the pairs. Good coverage at small n and near the bounds; the exact statement about the same
    data is :func:`sign_test_p`."""
    n = c.n
    if n == 0:
        return Interval(-1.0, 1.0)
    p2 = (c.both + c.wins) / n   # challenger
    p1 = (c.both + c.losses) / n  # champion
    l2, u2 = wilson(c.both + c.wins, n, level)
    l1, u1 = wilson(c.both + c.losses, n, level)
    den = (c.both + c.wins) * (c.losses + c.neither) * (c.both + c.losses) * (c.wins + c.neither)
    phi = (c.both * c.neither - c.wins * c.losses) / math.sqrt(den) if den else 0.0
    d = p2 - p1
    lo = d - math.sqrt(max(0.0, (p2 - l2) ** 2 - 2 * phi * (p2 - l2) * (u1 - p1) + (u1 - p1) ** 2))
    hi = d + math.sqrt(max(0.0, (u2 - p2) ** 2 - 2 * phi * (u2 - p2) * (p1 - l1) + (p1 - l1) ** 2))
    return Interval(max(-1.0, lo), min(1.0, hi))


# --------------------------------------------------------------------------- planning models


def case_probabilities(p: float, gain: float, concentration: float | None = None,
                       grid: int = 4000) -> tuple[float, float]:
    """``(P(win), P(loss))`` of one case drawn at random: the challenger alone solves it, or the
    champion alone does.

    Model: a case's success probability under the champion is ``q`` (exactly ``p`` when
    ``concentration`` is None; else ``q ~ Beta(p k, (1 - p) k)`` with ``k = concentration``, so
    cases differ in difficulty around ``p``) and ``clip(q + gain, 0, 1)`` under the challenger;
    the two rollouts of a case are independent given ``q``. Independent cases (None) are the
    least favourable for a paired test: for the same gain they give the most discordant cases.
    """
    if not 0 <= p <= 1:
        raise ValueError(f"baseline rate {p} must be in [0, 1]")
    if concentration is None:
        q2 = min(1.0, max(0.0, p + gain))
        return q2 * (1 - p), p * (1 - q2)
    if concentration <= 0:
        raise ValueError("concentration must be > 0")
    a, b = p * concentration, (1 - p) * concentration
    if a <= 0 or b <= 0:
        return case_probabilities(p, gain, None)
    # midpoint rule on the Beta density, in log space (exact enough for planning: 1e-6)
    logc = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    pw = pl = tot = 0.0
    for i in range(grid):
        q = (i + 0.5) / grid
        w = math.exp(logc + (a - 1) * math.log(q) + (b - 1) * math.log1p(-q)) / grid
        q2 = min(1.0, max(0.0, q + gain))
        tot += w
        pw += w * q2 * (1 - q)
        pl += w * q * (1 - q2)
    return pw / tot, pl / tot


def fixed_promote_probability(rule: Literal["champion_challenger", "paired_test",
                                            "unconditional"],
                              b: int, p_win: float, p_loss: float, alpha: float = 0.05) -> float:
    """Exact probability that a fixed-sample rule promotes, on ``b`` cases drawn independently
    with per-case win/loss probabilities (see :func:`case_probabilities`).

    ``champion_challenger``: P(wins > losses) (strictly more successes on the same cases).
    ``paired_test``: P(the exact one-sided sign test at ``alpha`` rejects), with the critical
    counts of :func:`sign_test_critical`.
    """
    import numpy as np

    if rule == "unconditional":
        return 1.0
    if rule not in ("champion_challenger", "paired_test"):
        raise ValueError(f"no exact formula for rule {rule!r}")
    disc = p_win + p_loss
    if disc <= 0 or b <= 0:
        return 0.0
    theta = p_win / disc
    span = 1 << max(6, (b - 1).bit_length())  # tables cached by size class, not for each b
    tails = _promote_tails(rule, round(theta, 15), alpha if rule == "paired_test" else 0.0, span)
    d = np.arange(b + 1)
    lf = _log_factorials(b)
    with np.errstate(divide="ignore"):
        logp = (lf[b] - lf[d] - lf[b - d] + d * math.log(disc)
                + (b - d) * (math.log1p(-disc) if disc < 1 else -np.inf))
    pmf = np.where(d == b, disc**b, np.exp(logp)) if disc >= 1 else np.exp(logp)
    return float(min(1.0, (pmf * tails[:b + 1]).sum()))


@lru_cache(maxsize=8)
def _log_factorials(n: int) -> np.ndarray:
    import numpy as np

    n = max(n, 1)
    return np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, n + 1)))])


@lru_cache(maxsize=64)
def _promote_tails(rule: str, theta: float, alpha: float, dmax: int) -> np.ndarray:
    """T[d] = P(the rule promotes | d discordant cases) = P(Bin(d, theta) >= k(d))."""
    import numpy as np

    out = np.zeros(dmax + 1)
    lf = _log_factorials(dmax)
    crit = _critical_counts(dmax, alpha) if rule == "paired_test" else None
    for d in range(1, dmax + 1):
        k = d // 2 + 1 if crit is None else crit[d]
        if k > d:
            continue
        w = np.arange(k, d + 1)
        logp = lf[d] - lf[w] - lf[d - w]
        if 0 < theta < 1:
            logp = logp + w * math.log(theta) + (d - w) * math.log1p(-theta)
            out[d] = float(np.exp(logp).sum())
        else:
            out[d] = 1.0 if theta >= 1 else 0.0
    return out


@lru_cache(maxsize=16)
def _critical_counts(dmax: int, alpha: float) -> tuple[int, ...]:
    """:func:`sign_test_critical` for every d up to ``dmax``, from Pascal's rows in exact
    integer arithmetic (one pass, no rounding)."""
    row = [1]
    out = [1]
    for d in range(1, dmax + 1):
        row = [1, *(row[i] + row[i + 1] for i in range(len(row) - 1)), 1]
        # tail(k) = sum(row[k:]) / 2^d, rounded once, exactly as binom_sf_half computes it
        tail, k = 0, d + 1
        while k > 0 and (tail + row[k - 1]) / 2**d <= alpha:
            tail += row[k - 1]
            k -= 1
        out.append(k)
    return tuple(out)


# --------------------------------------------------------------------------- sequential test

Spending = Literal["pocock", "obrien_fleming", "linear"]


@dataclass(frozen=True)
class SequentialDesign:
    """A group-sequential sign test on paired cases.

    Looks come after every ``block`` cases (the last at ``max_cases``). At look k, with n_k
    cases run, d_k of them discordant and w_k won by the challenger:

    - promote if ``w_k >= c_k``, where ``c_k`` is the smallest count such that the probability
      under H0 (each discordant case the challenger's with probability 1/2), given d_1..d_k, of
      crossing at this or an earlier look is at most ``alpha * f(n_k / max_cases)``, ``f`` the
      spending function (``f(1) = 1``: the last look spends what is left);
    - else keep the champion if Wald's log likelihood ratio of ``theta1`` against 1/2 is at most
      ``futility`` (non-binding: it only ever turns a later promotion into a keep, so it cannot
      raise the false-promotion rate);
    - else the decision is open: run the next block.
    """

    alpha: float = 0.05
    theta1: float = 0.6
    block: int = 10
    max_cases: int = 400
    spending: Spending = "pocock"
    futility: float | None = -1.2

    def __post_init__(self) -> None:
        if not 0 < self.alpha < 1:
            raise ValueError("alpha must be in (0, 1)")
        if not 0.5 < self.theta1 < 1:
            raise ValueError("theta1 (the challenger's share of discordant cases under the "
                             "alternative) must be in (0.5, 1)")
        if self.block < 1 or self.max_cases < 1:
            raise ValueError("block and max_cases must be >= 1")

    @classmethod
    def for_gain(cls, alpha: float, baseline: float, min_gain: float, *, block: int = 10,
                 max_cases: int = 400, spending: Spending = "pocock",
                 futility: float | None = -1.2) -> SequentialDesign:
        """The design for detecting ``min_gain`` over a champion at ``baseline``: the design
        alternative is the challenger's share of discordant cases when cases are independent
        (the least favourable case: most discordance for a given gain)."""
        pw, pl = case_probabilities(baseline, min(min_gain, 1 - baseline), None)
        theta1 = min(0.999, max(0.5001, pw / (pw + pl))) if pw + pl > 0 else 0.6
        return cls(alpha=alpha, theta1=theta1, block=block, max_cases=max_cases,
                   spending=spending, futility=futility)

    def spent(self, cases: int) -> float:
        """Alpha spent by a look after ``cases`` cases (Lan-DeMets spending functions)."""
        t = min(1.0, cases / self.max_cases)
        if t >= 1.0:
            return self.alpha
        if t <= 0:
            return 0.0
        if self.spending == "pocock":
            return self.alpha * math.log(1 + (math.e - 1) * t)
        if self.spending == "linear":
            return self.alpha * t
        z = NormalDist().inv_cdf(1 - self.alpha / 2)
        return 2 * (1 - NormalDist().cdf(z / math.sqrt(t)))

    def look_points(self) -> list[int]:
        """The case counts at which looks happen: block, 2 block, ..., max_cases."""
        pts = list(range(self.block, self.max_cases, self.block))
        return [*pts, self.max_cases]

    def llr(self, wins: int, losses: int) -> float:
        """Wald's log likelihood ratio of ``theta1`` against 1/2 for these discordant cases."""
        return wins * math.log(2 * self.theta1) + losses * math.log(2 * (1 - self.theta1))


@dataclass(frozen=True)
class Look:
    """One analysis of a sequential decision."""

    cases: int
    discordant: int
    wins: int
    threshold: int          #: promote iff wins >= threshold
    spent: float            #: probability under H0 of a promotion by this look (<= alpha)
    llr: float
    verdict: Literal["promote", "keep", "open"]

    def to_dict(self) -> dict[str, Any]:
        return {"cases": self.cases, "discordant": self.discordant, "wins": self.wins,
                "threshold": self.threshold, "alpha_spent": round(self.spent, 6),
                "llr": round(self.llr, 4), "verdict": self.verdict}


def _pmf_half(n: int) -> np.ndarray:
    import numpy as np

    return np.array([math.comb(n, j) for j in range(n + 1)], dtype=float) / 2.0**n


@lru_cache(maxsize=200_000)
def _state(design: SequentialDesign, steps: tuple[tuple[int, int], ...]
           ) -> tuple[Any, float, int]:
    """``(g, crossed, c)`` after the looks ``steps`` (each ``(cases, discordant increment)``):
    g[w] = P(W = w and no crossing yet) under H0, ``crossed`` the probability of a crossing so
    far, ``c`` the threshold of the last look. Cached on the prefix, so replaying a decision
    look by look costs one step per look."""
    import numpy as np

    if not steps:
        return np.array([1.0]), 0.0, 0
    g, crossed, _ = _state(design, steps[:-1])
    cases, dd = steps[-1]
    g = np.convolve(g, _pmf_half(dd)) if dd else g.copy()
    target = design.spent(cases)
    tail = np.cumsum(g[::-1])[::-1]  # tail[c] = P(W >= c, no crossing before)
    ok = np.nonzero(crossed + tail <= target)[0]
    c = int(ok[0]) if len(ok) else len(g)
    crossed = crossed + (float(tail[c]) if c < len(g) else 0.0)
    g = g.copy()
    g[c:] = 0.0
    return g, crossed, c


def sequential_looks(design: SequentialDesign, looks: Sequence[tuple[int, int, int]]
                     ) -> list[Look]:
    """Replay a sequential decision: ``looks`` are cumulative ``(cases, discordant, wins)`` at
    each analysis, in order. Returns one :class:`Look` per analysis up to and including the one
    that settles it (promote or keep); the last is ``open`` when none does.

    Why the false-promotion rate is at most ``alpha``: under H0 (the challenger is no better on
    any case, so each discordant case is its win with probability at most 1/2, independently),
    the wins given the discordant counts are a binomial random walk, and each threshold is
    chosen so that, given those counts, the probability of reaching any threshold by look k is
    at most ``alpha * f(t_k) <= alpha``. Stopping for futility, or having fewer looks, only
    removes chances to promote. The bound holds whatever the discordance rate, the case
    difficulties or the block sizes.
    """
    out: list[Look] = []
    steps: list[tuple[int, int]] = []
    last_cases = last_d = 0
    for cases, d, w in looks:
        if cases <= last_cases or d < last_d or not 0 <= w <= d or d - last_d > cases - last_cases:
            raise ValueError(f"looks must be cumulative and increasing: {looks}")
        steps.append((cases, d - last_d))
        last_cases, last_d = cases, d
        _, crossed, c = _state(design, tuple(steps))
        llr = design.llr(w, d - w)
        final = cases >= design.max_cases
        if w >= c:
            verdict: Literal["promote", "keep", "open"] = "promote"
        elif final or (design.futility is not None and llr <= design.futility):
            verdict = "keep"
        else:
            verdict = "open"
        out.append(Look(cases, d, w, c, crossed, llr, verdict))
        if verdict != "open":
            break
    return out


def sequential_operating_characteristics(design: SequentialDesign, p_win: float, p_loss: float,
                                         sims: int = 4000, seed: int = 0, base: int = 0
                                         ) -> dict[str, float]:
    """Monte-Carlo promotion probability and mean cases of a sequential design, on cases drawn
    independently with per-case win/loss probabilities (see :func:`case_probabilities`), with
    the same :func:`sequential_looks` the selector uses. ``base``: cases already planned
    (a training sample run first); it changes nothing here, the looks are at the same counts.
    Returns ``promote``, ``promote_se``, ``cases`` (mean), ``cases_se``."""
    import numpy as np

    rng = np.random.default_rng(seed)
    pts = design.look_points()
    n = design.max_cases
    promoted = np.zeros(sims)
    used = np.zeros(sims)
    for i in range(sims):
        u = rng.random(n)
        win = u < p_win
        disc = u < p_win + p_loss
        cw, cd = np.cumsum(win), np.cumsum(disc)
        looks = [(k, int(cd[k - 1]), int(cw[k - 1])) for k in pts]
        res = sequential_looks(design, looks)
        promoted[i] = res[-1].verdict == "promote"
        used[i] = res[-1].cases
    return {"promote": float(promoted.mean()),
            "promote_se": float(promoted.std(ddof=1) / math.sqrt(sims)) if sims > 1 else 0.0,
            "cases": float(used.mean()),
            "cases_se": float(used.std(ddof=1) / math.sqrt(sims)) if sims > 1 else 0.0}
