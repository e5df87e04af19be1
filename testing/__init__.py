"""Contract test classes and honest fakes for plugin authors and for hevo's own tests.

``from hevo.testing import SelectorContract, check_plugin`` gives the conformance tests of
:mod:`hevo.testing.contracts` (they need pytest); :mod:`hevo.testing.fakes` has the fake
simulator, interface, agent and optimizer, registered by ``HEVO_PLUGINS=hevo.testing.plugin``.
Names are imported on first use, so a worker process that loads the fakes never imports pytest.
"""

from __future__ import annotations

from typing import Any

_CONTRACTS = (
    "InterfaceContract",
    "PluginCheckError",
    "SelectorContract",
    "SimulatorContract",
    "TaskAgentContract",
    "check_plugin",
    "decode_image_size",
    "make_evaluation",
)

__all__ = list(_CONTRACTS)


def __getattr__(name: str) -> Any:
    if name in _CONTRACTS:
        from . import contracts

        return getattr(contracts, name)
    raise AttributeError(f"module 'hevo.testing' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_CONTRACTS])
