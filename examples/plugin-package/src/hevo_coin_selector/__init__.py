"""hevo-coin-selector: a selector that promotes a challenger on a seeded coin flip.

A random-search baseline for selection ablations: how much of Champion-Challenger's gain comes
from selecting at all? Importing this module is cheap (hevo.core and the standard library only),
as every plugin module must be: hevo imports it whenever it builds its plugin registry.
"""

from __future__ import annotations

import hashlib

from hevo.core import (
    Decision,
    Evaluation,
    PluginConfig,
    Selector,
    SelectorContext,
    hookimpl,
    pair_evaluations,
)
from pydantic import Field

__version__ = "0.1.0"
__all__ = ["CoinSelector"]


class CoinSelector(Selector):
    """Promote a challenger with probability ``p``, whatever its score.

    The coin is seeded by ``seed`` and the challenger's commit, so deciding twice on the same
    challenger gives the same answer (a resumed campaign makes the same decisions).
    """

    name = "coin"  # the spec's `type`: selector: {type: coin, p: 0.3}

    class Config(PluginConfig):  # strict: an unknown key in the spec is an error
        p: float = Field(0.5, ge=0, le=1, description="Probability of promoting a challenger.")
        seed: int = Field(0, ge=0, description="Seed of the coin; the same seed and challenger "
                          "always flip the same way.")

    config: Config

    def decide(self, champion: Evaluation, challenger: Evaluation,
               context: SelectorContext | None = None) -> Decision:
        """Called by hevo's loop when the challenger's evaluation has stopped: every planned
        case ran, since the inherited ``settled()`` never stops early. The coin ignores the
        scores, but ``pair_evaluations`` still refuses evaluations of different cases
        (``ValueError``) and any rollout that ended in an infrastructure error
        (``Undecidable``: no evidence about the harness). It never asks ``context`` for more
        cases."""
        pair_evaluations(champion, challenger)
        digest = hashlib.sha256(f"{self.config.seed}:{challenger.harness_commit}".encode())
        u = int.from_bytes(digest.digest()[:8], "big") / 2**64
        promote = u < self.config.p
        return Decision(
            promote=promote,
            reason=f"coin {u:.3f} {'<' if promote else '>='} p={self.config.p} "
                   f"({challenger.successes} vs {champion.successes} successes, not used)",
            statistic={"u": u, "p": self.config.p, "champion": champion.successes,
                       "challenger": challenger.successes},
        )

    # settled() is inherited: "never settled early", which is always correct.


@hookimpl
def hevo_register_selectors() -> list[type[Selector]]:
    """Return the selector classes of this package."""
    return [CoinSelector]
