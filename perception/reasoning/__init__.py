"""Reasoning backends: the paper's VLM-based high-level reasoning behind one interface.

A backend (``Reasoner``) parses a goal into main and sub-target categories, answers each stage's
``StageQuery`` with a ``Decision`` (alpha for the entities not yet scored, explore or find, an
explore direction, the entity to approach) and verifies the target in judge mode. Backends, by
``make_reasoner`` name:

- "cooccurrence" (default): ``PriorReasoner`` over room co-occurrence counted in procedural houses
  disjoint from the evaluation ones (``cooccurrence``, shipped in ``data/``).
- "embedding": the same rules over all-MiniLM-L6-v2 similarities of category names
  (``embedding``; needs the ``embedding`` extra).
- "uniform": the paper's "w/o LLM rating" ablation (alpha 0.5, direction from the frontier).
- "chat": a language model over the OpenAI chat-completions protocol (``chat``), with the
  co-occurrence prior as its fallback unless another is given.

Judge mode defaults to ``SimulatedJudge``, a simulation stand-in for the VLM's verification.
Nothing here imports JAX.
"""

from __future__ import annotations

from .chat import ChatError, ChatReasoner
from .cooccurrence import PRIOR_PATH, cooccurrence_matrix, load_prior
from .embedding import EmbeddingReasoner, embedding_matrix
from .judge import SimulatedJudge
from .prior import PriorReasoner, sector_of, uniform_reasoner
from .types import (DIRECTION_OFFSETS, DIRECTIONS, MODES, Decision, EntityView, GoalSpec,
                    JudgeRequest, Reasoner, StageQuery, Verdict)

__all__ = [
    "EntityView", "GoalSpec", "StageQuery", "Decision", "JudgeRequest", "Verdict", "Reasoner",
    "DIRECTIONS", "DIRECTION_OFFSETS", "MODES",
    "PriorReasoner", "uniform_reasoner", "sector_of", "cooccurrence_matrix", "load_prior",
    "PRIOR_PATH", "embedding_matrix", "EmbeddingReasoner", "ChatReasoner", "ChatError",
    "SimulatedJudge", "REASONERS", "cooccurrence_reasoner", "make_reasoner",
]

REASONERS = ("cooccurrence", "embedding", "uniform", "chat")


def cooccurrence_reasoner(path=None, judge=None, sub_targets: int = 2, **options) -> PriorReasoner:
    """``PriorReasoner`` over the co-occurrence prior file ``path`` (the shipped one by default),
    named "cooccurrence"; ``options`` go to ``PriorReasoner``."""
    matrix, meta = load_prior(path)
    source = f"{meta['source']}; {meta['num_houses']} houses, seeds {meta['seeds']}"
    return PriorReasoner(matrix, source=source, name="cooccurrence", judge=judge,
                         sub_targets=sub_targets, **options)


def make_reasoner(name: str = "cooccurrence", **options) -> Reasoner:
    """The backend called ``name`` (one of ``REASONERS``), built with ``options``.

    "cooccurrence" takes ``cooccurrence_reasoner``'s arguments, "embedding" ``EmbeddingReasoner``'s,
    "uniform" ``judge``, "chat" ``ChatReasoner``'s (``fallback`` defaulting to the co-occurrence
    prior).

    Raises:
      ValueError: an unknown name (the message lists the known ones).
    """
    if name == "cooccurrence":
        return cooccurrence_reasoner(**options)
    if name == "embedding":
        return EmbeddingReasoner(**options)
    if name == "uniform":
        return uniform_reasoner(**options)
    if name == "chat":
        options.setdefault("fallback", cooccurrence_reasoner())
        return ChatReasoner(**options)
    raise ValueError(f"unknown reasoner {name!r}; known: {', '.join(REASONERS)}")
