"""Builtin selectors: ``unconditional``, ``champion_challenger``, ``paired_test`` and
``sequential``."""

from ._rules import ChampionChallenger, PairedTest, Unconditional, paired_counts, sign_test_p
from ._sequential import Sequential

__all__ = ["ChampionChallenger", "PairedTest", "Sequential", "Unconditional", "paired_counts",
           "sign_test_p"]
