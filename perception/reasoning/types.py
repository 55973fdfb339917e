"""The contracts between the agent and a reasoning backend (the paper's VLM-based reasoning).

Per stage the agent sends a ``StageQuery`` (the goal, the pose, the episode's confirmed GSSL
entities and the unexplored frontier ahead) and gets a ``Decision`` (alpha for every entity, the
mode, an explore direction and the entity to approach). In judge mode it sends a ``JudgeRequest``
and gets a ``Verdict``. Every backend implements ``Reasoner``.

Legend: ``N`` entity rows of one episode, ``T`` judge-scan frames, ``h, w`` their size.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ["EntityView", "DIRECTIONS", "DIRECTION_OFFSETS", "MODES", "GoalSpec", "StageQuery",
           "Decision", "JudgeRequest", "Verdict", "Reasoner"]

DIRECTIONS = ("left-front", "front", "right-front")
# radians from the heading, counter-clockwise positive, one per DIRECTIONS entry
DIRECTION_OFFSETS = (math.pi / 3, 0.0, -math.pi / 3)
MODES = ("explore", "find")


@dataclasses.dataclass(frozen=True)
class EntityView:
    """One episode's confirmed GSSL entities, as numpy rows.

    Attributes:
      slot: i64[N], the entity's GSSL slot index.
      label: i64[N], category id.
      center: f32[N, 3], box centre, world metres.
      size: f32[N, 3], box sides.
      kind: i64[N], ``perception.gssl`` MAIN, SUB or NODE.
      explored: bool[N], visited.
      suppressed: bool[N], a misdetection found in judge mode.
      score: f32[N], alpha; NaN where not yet scored.
    """

    slot: np.ndarray  # [N]
    label: np.ndarray  # [N]
    center: np.ndarray  # [N, 3]
    size: np.ndarray  # [N, 3]
    kind: np.ndarray  # [N]
    explored: np.ndarray  # [N]
    suppressed: np.ndarray  # [N]
    score: np.ndarray  # [N]

    @classmethod
    def empty(cls) -> "EntityView":
        """A view with no entities (N = 0)."""
        return cls(slot=np.zeros(0, np.int64), label=np.zeros(0, np.int64),
                   center=np.zeros((0, 3), np.float32), size=np.zeros((0, 3), np.float32),
                   kind=np.zeros(0, np.int64), explored=np.zeros(0, bool),
                   suppressed=np.zeros(0, bool), score=np.zeros(0, np.float32))


@dataclasses.dataclass(frozen=True)
class GoalSpec:
    """A goal parsed into the categories the GSSL tracks as MAIN and SUB.

    Attributes:
      goal: the goal's name, e.g. "chair".
      main: category ids of the main target.
      sub: category ids of sub-targets (related objects that lead to it).
    """

    goal: str
    main: tuple[int, ...]
    sub: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class StageQuery:
    """What a backend sees at the start of one episode's stage.

    Attributes:
      episode_key: stable id of the episode ("scene/episode"), for caching and seeding.
      stage: stage index within the episode.
      goal: the parsed goal.
      pose: f32[3], x, y (metres) and yaw (radians counter-clockwise from +x).
      entities: the episode's confirmed entities (N rows).
      frontier: f32[3], unexplored-frontier mass (metres of frontier) per DIRECTIONS sector.
      gssl_json: the paper's GSSL records of these entities (``perception.gssl_json``).
    """

    episode_key: str
    stage: int
    goal: GoalSpec
    pose: np.ndarray  # [3]
    entities: EntityView
    frontier: np.ndarray  # [3]
    gssl_json: list


@dataclasses.dataclass(frozen=True)
class Decision:
    """A backend's answer to one ``StageQuery``.

    Attributes:
      scores: f32[N], alpha in [0, 1] for every entity row (already-scored rows keep theirs).
      mode: one of MODES.
      direction: one of DIRECTIONS.
      target: row index of the entity to approach in find mode, -1 otherwise.
      backend: the name of the backend that produced it.
      fallback: why a fallback backend answered instead; None if none did.
    """

    scores: np.ndarray  # [N]
    mode: str
    direction: str
    target: int
    backend: str
    fallback: str | None = None


@dataclasses.dataclass(frozen=True)
class JudgeRequest:
    """Judge mode: is the approached entity the goal?

    Attributes:
      episode_key: stable id of the episode.
      attempt: judge attempt index within the episode (seeds the simulated judge).
      goal: the parsed goal.
      label: the entity's GSSL label.
      evidence: SIMULATION STAND-IN: the largest fraction of a judge frame's pixels that are
        truly the goal category, computed by the simulator from the renderer (a VLM would look
        at the images instead).
      images: u8[T, h, w, 3] RGB judge frames (the agent's latest: its approach and its turns
        toward the entity) for a vision backend, or None.
    """

    episode_key: str
    attempt: int
    goal: GoalSpec
    label: int
    evidence: float
    images: np.ndarray | None  # [T, h, w, 3]


@dataclasses.dataclass(frozen=True)
class Verdict:
    """A judge's answer: ``confirmed``, by ``backend``; ``fallback`` says why a fallback judged."""

    confirmed: bool
    backend: str
    fallback: str | None = None


@runtime_checkable
class Reasoner(Protocol):
    """A reasoning backend: goal parsing, per-stage decisions (batched) and judge verification.

    A backend that waits on a server may also have ``submit(queries) -> list[Future[Decision]]``
    (``ChatReasoner``): the agent then asks and goes on stepping the other slots, and plans a
    slot's stage when its answer comes back.

    Attributes:
      name: short name, as ``make_reasoner`` takes it.
      description: what it is, for reports (a simulated or stand-in backend says so).
    """

    name: str
    description: str

    def parse_goal(self, goal: str) -> GoalSpec: ...

    def decide(self, queries: Sequence[StageQuery]) -> list[Decision]: ...

    def verify(self, request: JudgeRequest) -> Verdict: ...
