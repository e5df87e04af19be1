"""Builtin selectors: ``unconditional``, ``champion_challenger`` and ``paired_test``."""

from ._rules import ChampionChallenger, PairedTest, Unconditional, paired_counts, sign_test_p

__all__ = ["ChampionChallenger", "PairedTest", "Unconditional", "paired_counts", "sign_test_p"]
