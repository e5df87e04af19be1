"""Contract test classes and honest fakes for plugin authors and for hevo's own tests.

``from hevo.testing import SelectorContract, check_plugin`` gives the conformance tests of
:mod:`hevo.testing.contracts` (they need pytest); :mod:`hevo.testing.fakes` has the fake
simulator, interface, agent and optimizer, registered by ``HEVO_PLUGINS=hevo.testing.plugin``;
:mod:`hevo.testing.model_servers` has local servers that speak the OpenAI Responses, Anthropic
Messages and chat-completions protocols and replay scripted model turns.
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

_PLUGIN_CONTRACTS = ("ExecutorContract", "OptimizerContract", "fake_jobs")

_SERVERS = (
    "Call",
    "ChatServer",
    "Exchange",
    "Fail",
    "LiftPolicy",
    "MessagesServer",
    "ResponsesServer",
    "ScriptedServer",
    "Stall",
    "Tokens",
    "ToolOutput",
    "Turn",
    "llm_plugin_env",
    "loopback_only",
    "run_with",
)

__all__ = [*_CONTRACTS, *_PLUGIN_CONTRACTS, *_SERVERS]


def __getattr__(name: str) -> Any:
    if name in _CONTRACTS:
        from . import contracts

        return getattr(contracts, name)
    if name in _PLUGIN_CONTRACTS:
        from . import plugin_contracts

        return getattr(plugin_contracts, name)
    if name in _SERVERS:
        from . import model_servers

        return getattr(model_servers, name)
    raise AttributeError(f"module 'hevo.testing' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_CONTRACTS, *_PLUGIN_CONTRACTS, *_SERVERS])
