"""The agent's pure core: `AgentCore` (typed inputs in, actions out) and its parts."""

from agent.agentcore.actions import AddMetadata, Log, Record, RecordRaw, Rotate, Send, Submit, SummaryChanged
from agent.agentcore.core import AgentCore
from agent.agentcore.jobs import EstimationWorker, LearnResult, ReplanResult, UpdateResult

__all__ = ["AgentCore", "EstimationWorker", "UpdateResult", "LearnResult", "ReplanResult", "Send", "RecordRaw",
           "Record", "AddMetadata", "Rotate", "Submit", "Log", "SummaryChanged"]
