"""Seeds: one rule for every command, so a rollout is reproducible whichever command runs it."""

from __future__ import annotations

import hashlib

from .models import Case


def stable_seed(*parts: object) -> int:
    """A 32-bit seed from any parts, the same in every process and on every machine."""
    h = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:4], "big")


def rollout_seed(spec_seed: int, case_set: str, tree: str, case: Case) -> int:
    """The one seeding rule of a rollout's noise (``hevo run``, ``hevo eval`` and ``hevo try``):
    by the harness's content (its tree), not its commit id, so the same harness on the same
    case draws the same noise in any campaign and any command."""
    return stable_seed(spec_seed, case_set, tree, case.key)
