"""The MVP-Nav agent over a batch of episode slots (``BatchAgent``), its settings and planner."""
from .batch_agent import BatchAgent, EpisodeJob, EpisodeOutcome
from .planning import Planner
from .settings import AgentSettings

__all__ = ["AgentSettings", "BatchAgent", "EpisodeJob", "EpisodeOutcome", "Planner"]
