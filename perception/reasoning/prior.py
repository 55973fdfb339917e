"""A reasoning backend from a fixed category prior: rules that stand in for the VLM's choices.

``PriorReasoner`` holds ``P[goal, other]`` in [0, 1], how strongly an object of ``other``
indicates that the goal is near (``cooccurrence`` counts it from houses, ``embedding`` from a
sentence-embedding model), and answers every query by these rules:

- Goal: the main target is the goal's category; the sub-targets are the ``sub_targets``
  categories of highest ``P[main, .]`` with ``P > 0``, leaving out void/floor/wall/door and the goal
  (ties to the lower id).
- Scores: a suppressed row (a misdetection found in judge mode) gets 0, whatever it had; an
  already-scored row keeps its score; an unscored MAIN row gets 1 and any other unscored row
  ``max over the main categories m of P[m, label]``.
- Mode: "find" when a non-suppressed MAIN entity is known, the target being the nearest one to
  the agent (horizontal distance, ties to the lower row); else "explore", target -1.
- Direction: per DIRECTIONS sector (60 degrees wide, centred on its offset from the heading, so the
  three cover the forward half-plane), ``entity_weight`` times the summed alpha of the unexplored,
  non-suppressed entities whose bearing falls in it, plus ``frontier_weight`` times the sector's
  share of the frontier; the largest wins, ties going to "front", then "left-front".
- Verification: the ``judge``.

``uniform_reasoner`` is the paper's "w/o LLM rating" ablation on the same rules. Every step is
numpy, vectorised over the queries of a batch.

Legend: ``Q`` queries, ``C`` categories, ``M`` entity rows of all the queries together.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from eval.world.scenes.vocabulary import CATEGORIES, STRUCTURE, category_id

from ..gssl import MAIN
from .judge import SimulatedJudge
from .types import (DIRECTION_OFFSETS, DIRECTIONS, Decision, GoalSpec, JudgeRequest, StageQuery,
                    Verdict)

__all__ = ["PriorReasoner", "uniform_reasoner", "sector_of"]

_HALF_SECTOR = math.pi / 6
_BY_OFFSET = np.argsort(DIRECTION_OFFSETS)  # DIRECTIONS indices from the rightmost sector
# preference among equal direction scores: front, then left-front, then right-front
_TIE_ORDER = np.array([DIRECTIONS.index(d) for d in ("front", "left-front", "right-front")])


def sector_of(bearing: np.ndarray) -> np.ndarray:
    """i64[...]: the DIRECTIONS index of each bearing (radians from the heading, counter-clockwise),
    -1 outside the three sectors (behind the agent). The sectors split [-90, 90) degrees into
    60-degree bins, so a bearing on a border goes to the sector counter-clockwise of it."""
    wrapped = (np.asarray(bearing, np.float64) + math.pi) % (2 * math.pi) - math.pi
    bin_ = np.floor((wrapped + math.pi / 2) / (2 * _HALF_SECTOR)).astype(np.int64)
    inside = (bin_ >= 0) & (bin_ < len(DIRECTIONS))
    return np.where(inside, _BY_OFFSET[np.clip(bin_, 0, len(DIRECTIONS) - 1)], -1)


def _rows(queries: Sequence[StageQuery], field: str, dtype) -> np.ndarray:
    """The entity field ``field`` of all the queries, concatenated: ``[M, ...]``."""
    return np.concatenate([np.asarray(getattr(q.entities, field), dtype) for q in queries])


class PriorReasoner:
    """The rules of the module docstring over a category prior.

    Args:
      matrix: f32[C, C], ``P[goal category, other category]`` in [0, 1].
      source: where the matrix comes from (for ``description``).
      name: the backend's name.
      judge: what ``verify`` asks.
      sub_targets: how many sub-target categories ``parse_goal`` picks.
      frontier_weight: weight of the frontier share in the direction score.
      entity_weight: weight of the entities' alpha in the direction score (0: frontier only).

    Raises:
      ValueError: ``matrix`` is not square over the vocabulary or has values outside [0, 1].
    """

    def __init__(self, matrix: np.ndarray, source: str, name: str, judge=None,
                 sub_targets: int = 2, *, frontier_weight: float = 1.0,
                 entity_weight: float = 1.0):
        matrix = np.asarray(matrix, np.float32)
        c = len(CATEGORIES)
        if matrix.shape != (c, c):
            raise ValueError(f"matrix must be {c} x {c} (the vocabulary), got {matrix.shape}")
        if not (np.all(matrix >= 0) and np.all(matrix <= 1)):
            raise ValueError("matrix values must lie in [0, 1]")
        self.matrix = matrix
        self.source = source
        self.name = name
        self.judge = SimulatedJudge() if judge is None else judge
        self.sub_targets = int(sub_targets)
        self.frontier_weight = float(frontier_weight)
        self.entity_weight = float(entity_weight)
        self.description = (f"{name}: fixed category prior standing in for the VLM ({source}); "
                            f"judge: {self.judge.description}")

    def __repr__(self) -> str:
        return f"PriorReasoner(name={self.name!r}, source={self.source!r}, judge={self.judge!r})"

    def parse_goal(self, goal: str) -> GoalSpec:
        """The goal's main category and its ``sub_targets`` most indicative categories.

        Raises:
          ValueError: ``goal`` is not an object category of the vocabulary.
        """
        if goal not in CATEGORIES or goal in STRUCTURE:
            raise ValueError(f"unknown goal {goal!r}; goals are object categories of "
                             f"eval.world.scenes.vocabulary.CATEGORIES, e.g. chair, bed, toilet")
        main = category_id(goal)
        row = self.matrix[main].astype(np.float64)
        row[[category_id(s) for s in STRUCTURE] + [main]] = -1.0
        order = np.argsort(-row, kind="stable")[: self.sub_targets]
        return GoalSpec(goal=goal, main=(main,), sub=tuple(int(i) for i in order if row[i] > 0))

    def decide(self, queries: Sequence[StageQuery]) -> list[Decision]:
        """One Decision per query, by the rules of the module docstring."""
        if not queries:
            return []
        counts = [len(q.entities.label) for q in queries]
        qid = np.repeat(np.arange(len(queries)), counts)  # [M]
        label, kind = _rows(queries, "label", np.int64), _rows(queries, "kind", np.int64)
        explored, suppressed = _rows(queries, "explored", bool), _rows(queries, "suppressed", bool)
        old = _rows(queries, "score", np.float32)
        center = _rows(queries, "center", np.float32)  # [M, 3]
        pose = np.stack([np.asarray(q.pose, np.float64) for q in queries])  # [Q, 3]
        goal_rows = np.stack([self.matrix[list(q.goal.main)].max(0) for q in queries])  # [Q, C]

        prior = np.where(kind == MAIN, 1.0, goal_rows[qid, label])
        scores = np.where(np.isnan(old), prior, old)
        scores = np.where(suppressed, 0.0, scores).astype(np.float32)  # [M]

        offset = center[:, :2] - pose[qid, :2]  # [M, 2]
        dist = np.hypot(offset[:, 0], offset[:, 1])
        sector = sector_of(np.arctan2(offset[:, 1], offset[:, 0]) - pose[qid, 2])
        pull = np.zeros((len(queries), len(DIRECTIONS)))  # [Q, 3]
        counted = (sector >= 0) & ~explored & ~suppressed
        np.add.at(pull, (qid[counted], sector[counted]), scores[counted])
        frontier = np.stack([np.asarray(q.frontier, np.float64) for q in queries])  # [Q, 3]
        total = frontier.sum(1, keepdims=True)
        share = np.divide(frontier, total, out=np.zeros_like(frontier), where=total > 0)
        value = self.entity_weight * pull + self.frontier_weight * share
        best = _TIE_ORDER[np.argmax(value[:, _TIE_ORDER] >= value.max(1, keepdims=True) - 1e-9,
                                    axis=1)]  # [Q]

        candidate = (kind == MAIN) & ~suppressed
        decisions, start = [], 0
        for q, n in enumerate(counts):
            rows = np.flatnonzero(candidate[start:start + n])
            target = int(rows[np.argmin(dist[start:start + n][rows])]) if rows.size else -1
            decisions.append(Decision(
                scores=scores[start:start + n], mode="find" if target >= 0 else "explore",
                direction=DIRECTIONS[best[q]], target=target, backend=self.name))
            start += n
        return decisions

    def verify(self, request: JudgeRequest) -> Verdict:
        """The judge's verdict."""
        return self.judge.verify(request)


def uniform_reasoner(judge=None) -> PriorReasoner:
    """The paper's "w/o LLM rating" ablation: every unscored entity gets alpha 0.5 (MAIN still 1,
    suppressed 0), no sub-targets, the prior's mode rule, and the direction from the frontier
    alone."""
    matrix = np.full((len(CATEGORIES), len(CATEGORIES)), 0.5, np.float32)
    return PriorReasoner(matrix, source="alpha 0.5 for every entity (w/o LLM rating ablation)",
                         name="uniform", judge=judge, sub_targets=0, entity_weight=0.0)
