"""The simulated judge: a SIMULATION STAND-IN for the VLM's judge-mode verification.

The paper's VLM looks at the judge frames and confirms whether the goal is present. In
simulation the truth is known from the renderer (``JudgeRequest.evidence``, the largest fraction
of a judge frame's pixels that are truly the goal category); this judge reports it, wrong with
probability ``1 - accuracy``. Each verdict draws from its own random stream, seeded by a stable
hash of ``(seed, episode_key, attempt)``, so verdicts do not depend on batch order or on the
process.
"""

from __future__ import annotations

import hashlib

import numpy as np

from .types import JudgeRequest, Verdict

__all__ = ["SimulatedJudge"]


class SimulatedJudge:
    """A judge that is right with probability ``accuracy`` (1.0: the oracle judge).

    Args:
      accuracy: probability that the verdict equals the truth, in [0, 1].
      evidence_threshold: the truth is ``evidence >= evidence_threshold``.
      seed: mixed into every verdict's stream.

    Raises:
      ValueError: ``accuracy`` outside [0, 1].
    """

    name = "simulated-judge"

    def __init__(self, accuracy: float = 0.9, evidence_threshold: float = 0.02, seed: int = 0):
        if not 0.0 <= accuracy <= 1.0:
            raise ValueError(f"accuracy must be in [0, 1], got {accuracy}")
        self.accuracy = float(accuracy)
        self.evidence_threshold = float(evidence_threshold)
        self.seed = int(seed)
        self.description = (
            f"SIMULATION STAND-IN for the VLM judge: the renderer's ground truth (goal pixels near "
            f"the entity >= {self.evidence_threshold:g} of the scan), reported correctly with "
            f"probability {self.accuracy:g}")

    def __repr__(self) -> str:
        return (f"SimulatedJudge(accuracy={self.accuracy}, "
                f"evidence_threshold={self.evidence_threshold}, seed={self.seed})")

    def _uniform(self, episode_key: str, attempt: int) -> float:
        """A uniform draw in [0, 1) from the stream of ``(seed, episode_key, attempt)``."""
        digest = hashlib.sha256(f"{self.seed}\x1f{episode_key}\x1f{attempt}".encode()).digest()
        return float(np.random.default_rng(int.from_bytes(digest[:8], "little")).random())

    def verify(self, request: JudgeRequest) -> Verdict:
        """The verdict on ``request``: the truth, flipped with probability ``1 - accuracy``."""
        truth = request.evidence >= self.evidence_threshold
        correct = self._uniform(request.episode_key, request.attempt) < self.accuracy
        return Verdict(confirmed=truth if correct else not truth, backend=self.name)
