"""hevo's control plane and the contracts every plugin implements.

Plugins, third-party ones included, import only from here.
"""

from __future__ import annotations

from .contracts import (
    Controls,
    Executor,
    Feedback,
    Frame,
    Image,
    Interface,
    Optimizer,
    Plugin,
    PluginConfig,
    Pose,
    ProposalRequest,
    RolloutJob,
    Scene,
    Selector,
    Simulator,
    TaskAgent,
    TaskInfo,
)
from .errors import (
    BudgetExceeded,
    GateError,
    HarnessError,
    HevoError,
    PluginError,
    ResumeError,
    SpecError,
)
from .hookspecs import hookimpl
from .models import (
    Case,
    CaseSet,
    Decision,
    Evaluation,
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

__version__ = "0.1.0"

__all__ = [
    "AgentSession",
    "BudgetExceeded",
    "Case",
    "CaseSet",
    "Controls",
    "Decision",
    "Evaluation",
    "Executor",
    "ExitReason",
    "Feedback",
    "Frame",
    "GateError",
    "GateResult",
    "HarnessError",
    "HevoError",
    "Image",
    "Interface",
    "Optimizer",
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
    "Round",
    "Scene",
    "Selector",
    "Simulator",
    "SpecError",
    "TaskAgent",
    "TaskInfo",
    "TimelineEvent",
    "Tool",
    "ToolError",
    "ToolResult",
    "Toolbox",
    "Usage",
    "hookimpl",
]
