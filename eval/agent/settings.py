"""What the agent needs to know beyond the planner's params: the protocol and the loop's knobs."""
from __future__ import annotations

import dataclasses
import math

from eval.world.protocol import Protocol
from mvpnav_jax import PlannerParams

__all__ = ["AgentSettings"]


@dataclasses.dataclass(frozen=True)
class AgentSettings:
    """The MVP-Nav loop's settings (``eval.run.config`` builds them from a config's sections).

    Attributes:
      protocol: the evaluation protocol (turn angle, step, step limit, camera height).
      params: the planner's ``PlannerParams`` (its turn angle and step match the protocol's).
      scan_turns: turns of the opening scan; 0 for one full turn at the protocol's angle.
      stage_max_frames: frames per stage (the paper: at most about 30).
      stage_max_steps: steps after which a stage ends (the paper: 30).
      min_stage_steps: steps a stage lasts at least before entering ``replan_radius`` of g_mid
        may end it.
      judge_radius: metres from the target entity's seen surface (its box when none was seen)
        within which judge mode starts.
      judge_max_turns: turns judge mode may take to face the target before it verifies anyway.
      judge_stop_gap, judge_max_steps: facing the target, judge mode steps forward (at most
        ``judge_max_steps`` times) while it is farther than ``judge_stop_gap`` metres from the
        target's seen surface and the agent's map is free ahead, then verifies.
      judge_frames: the agent's latest frames the judge looks at (the approach and the turns
        toward the target): an object above the camera's view when close, as a wall-mounted
        TV, is in the frames of the approach.
      keep_goal_stages, keep_goal_unknown: an explore stage that ran out of steps before g_mid
        keeps that g_mid for the next stage (at most ``keep_goal_stages`` stages in a row; 0:
        never) while it is free and has unknown cells within ``keep_goal_unknown`` metres.
      blocked_steps: steps in a row whose local solve cannot reach the projected target, or whose
        short-term goal is not floor in the frame, after which the stage ends: the global field
        predates the collisions that closed its way, and the map learns what the frames show only
        at a stage's end; 0: never.
      stuck_steps: steps without ``stuck_distance`` of progress after which recovery starts.
      stuck_distance: metres.
      recovery_steps: scripted steps of a recovery (a turn away, then forward).
      planner_entities: entity rows exported to the planner.
      gssl_capacity: entity slots of the GSSL.
      semantic_reprojection: the floor-mask safety check (ablation: off).
      exploration_memory: entities detected in an earlier stage are discounted (the paper's
        eta: 0.5, ``PlannerParams.eta_explored``), new ones are not (ablation: off).
      occupancy_stride, min_baseline, iou_threshold, map_range, free_space:
        ``perception.pipeline.stage_update``'s.
      collision_radius: metres; a collision marks a disc this wide where the agent tried to go.
      replan_every_step: perception, reasoning and the global plan at every step, as the peers'
        loops recompute (the reference of ``mvpnav bench eval``), instead of once per stage.
    """

    protocol: Protocol = Protocol()
    params: PlannerParams = PlannerParams()
    scan_turns: int = 0
    stage_max_frames: int = 30
    stage_max_steps: int = 30
    min_stage_steps: int = 5
    judge_radius: float = 0.7
    judge_max_turns: int = 6
    judge_stop_gap: float = 0.4
    judge_max_steps: int = 4
    judge_frames: int = 8
    keep_goal_stages: int = 2
    keep_goal_unknown: float = 1.0
    blocked_steps: int = 2
    stuck_steps: int = 12
    stuck_distance: float = 0.3
    recovery_steps: int = 6
    planner_entities: int = 32
    gssl_capacity: int = 128
    semantic_reprojection: bool = True
    exploration_memory: bool = True
    occupancy_stride: int = 2
    min_baseline: float = 0.3
    iou_threshold: float = 0.15
    map_range: float = 5.0
    free_space: bool = True
    collision_radius: float = 0.1
    replan_every_step: bool = False

    @property
    def turns_per_scan(self) -> int:
        """Turns of the opening scan."""
        return self.scan_turns or round(360.0 / self.protocol.turn_angle_deg)

    @property
    def turn_angle(self) -> float:
        """Radians of one turn."""
        return math.radians(self.protocol.turn_angle_deg)
