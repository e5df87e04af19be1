"""hevo's control plane and the contracts every plugin implements.

Plugins, third-party ones included, import only from here. Names load on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .contracts import (
        Controls,
        Executor,
        Feedback,
        Frame,
        FrameBlob,
        Image,
        Interface,
        Optimizer,
        Pairing,
        Plugin,
        PluginConfig,
        Pose,
        ProposalRequest,
        RolloutJob,
        RolloutOutcome,
        Scene,
        Selector,
        SelectorContext,
        Simulator,
        TaskAgent,
        TaskInfo,
        Undecidable,
        interleave_by_task,
        pair_evaluations,
    )
    from .errors import (
        BudgetExceeded,
        GateError,
        HarnessError,
        HevoError,
        PluginError,
        ResumeError,
        SandboxError,
        SpecError,
        unknown_task,
    )
    from .gate import is_protected
    from .harness import git
    from .hookspecs import hookimpl
    from .models import (
        Case,
        CaseSet,
        Decision,
        Evaluation,
        EvaluationSummary,
        ExitReason,
        GateResult,
        Proposal,
        RejectedEntry,
        Rollout,
        Round,
        TimelineEvent,
        Usage,
    )
    from .session import AgentSession
    from .tools import Tool, Toolbox, ToolError, ToolResult

_WHERE = {
    "AgentSession": "session",
    "BudgetExceeded": "errors",
    "Case": "models",
    "CaseSet": "models",
    "Controls": "contracts",
    "Decision": "models",
    "Evaluation": "models",
    "EvaluationSummary": "models",
    "Executor": "contracts",
    "ExitReason": "models",
    "Feedback": "contracts",
    "Frame": "contracts",
    "FrameBlob": "contracts",
    "GateError": "errors",
    "GateResult": "models",
    "HarnessError": "errors",
    "HevoError": "errors",
    "Image": "contracts",
    "Interface": "contracts",
    "Optimizer": "contracts",
    "Pairing": "contracts",
    "Plugin": "contracts",
    "PluginConfig": "contracts",
    "PluginError": "errors",
    "Pose": "contracts",
    "Proposal": "models",
    "ProposalRequest": "contracts",
    "RejectedEntry": "models",
    "ResumeError": "errors",
    "SandboxError": "errors",
    "Rollout": "models",
    "RolloutJob": "contracts",
    "RolloutOutcome": "contracts",
    "Round": "models",
    "Scene": "contracts",
    "Selector": "contracts",
    "SelectorContext": "contracts",
    "Simulator": "contracts",
    "SpecError": "errors",
    "TaskAgent": "contracts",
    "TaskInfo": "contracts",
    "TimelineEvent": "models",
    "Tool": "tools",
    "ToolError": "tools",
    "ToolResult": "tools",
    "Toolbox": "tools",
    "Undecidable": "contracts",
    "Usage": "models",
    "git": "harness",
    "hookimpl": "hookspecs",
    "interleave_by_task": "contracts",
    "is_protected": "gate",
    "pair_evaluations": "contracts",
    "unknown_task": "errors",
}


def __getattr__(name: str) -> Any:
    # lazy: `hevo --help` must not pay for pydantic and pluggy
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'hevo.core' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


__version__ = "0.1.0"

__all__ = [
    "AgentSession",
    "BudgetExceeded",
    "Case",
    "CaseSet",
    "Controls",
    "Decision",
    "Evaluation",
    "EvaluationSummary",
    "Executor",
    "ExitReason",
    "Feedback",
    "Frame",
    "FrameBlob",
    "GateError",
    "GateResult",
    "HarnessError",
    "HevoError",
    "Image",
    "Interface",
    "Optimizer",
    "Pairing",
    "Plugin",
    "PluginConfig",
    "PluginError",
    "Pose",
    "Proposal",
    "ProposalRequest",
    "RejectedEntry",
    "ResumeError",
    "Rollout",
    "RolloutJob",
    "RolloutOutcome",
    "Round",
    "SandboxError",
    "Scene",
    "Selector",
    "SelectorContext",
    "Simulator",
    "SpecError",
    "TaskAgent",
    "TaskInfo",
    "TimelineEvent",
    "Tool",
    "ToolError",
    "ToolResult",
    "Toolbox",
    "Undecidable",
    "Usage",
    "git",
    "hookimpl",
    "interleave_by_task",
    "is_protected",
    "pair_evaluations",
    "unknown_task",
]
