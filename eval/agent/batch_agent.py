"""The MVP-Nav agent (the paper's Algorithm 1) for B episodes at once, one slot each.

Per episode: the opening scan (a full turn in place), then stages. A stage ends after
``stage_max_steps`` steps (its frames fill the stage buffer), when the agent comes within
``replan_radius`` of g_mid (the paper starts the next reasoning there), when it reaches g_mid, or
after a recovery. At a stage's end its frames go through the perception backends and
``perception.pipeline.stage_update`` (map and GSSL), the reasoning backend scores the new
entities and picks the mode and direction, and the planner fixes g_mid and its global field.
Every step the planner picks the action toward the short-term goal, with the floor-mask safety
check. In find mode, once the agent is within ``judge_radius`` of the target's box, judge mode
turns it toward the target and asks the reasoning backend to verify: confirmed, it calls STOP;
rejected, the entity is suppressed (exported with a low score) and exploration goes on.
Collisions mark the cells the agent tried to enter in its own map; no progress for
``stuck_steps`` steps starts a scripted recovery.

What the agent reads: its frames (through the perception backends), odometry (its pose), its own
map and GSSL. The simulated backends stand in for the foundation models and read the renderer's
ground truth, with noise (``perception.backends.simulated``); the simulated judge reads how much
of the judge frames truly shows the goal category (``JudgeRequest.evidence``), standing in for a
VLM looking at it. Nothing else reads the scene.

A reasoning backend with ``submit`` (a model behind a server) is asked without waiting: a slot
whose stage ended holds still, neither stepping nor counting steps, until its decision comes back,
while the other slots go on; the agent waits only when every busy slot does. An episode's record
does not depend on when its answers came.

An exception in one episode's own work (its start, perception, reasoning, phase logic, record)
ends that episode only: its record names the error (``stop_reason`` "error") and the slot takes
the next episode. The batched kernels serve every slot at once; an exception there stops the run
(the finished episodes are on disk and ``--resume`` goes on).

Legend: ``B`` slots, ``H, W`` map, ``h, w`` image, ``C`` categories.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import traceback
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import torch

from eval.world.episodes import Episode, goal_distance_field
from eval.world.metrics import distance_to_goal_host, metrics_from_distance
from eval.world.scenes import Scene
from eval.world.scenes.vocabulary import CATEGORIES, category_id
from eval.world.sim import CameraConfig, ScenePool, SimState, render, reset, step
from eval.world.sim.scene_pool import bucket
from mvpnav_jax import (MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, CameraView, PlannerParams,
                        batched, resolve_strategy)
from perception import gssl as G
from perception import occupancy
from perception.backends import RenderedStage
from perception.pipeline import init, reset_rows, select_rows, stage_update, write_rows
from perception.reasoning import (DIRECTION_OFFSETS, DIRECTIONS, GoalSpec, JudgeRequest, Reasoner,
                                  StageQuery)
from perception.gssl_json import gssl_json
from perception.stage import StageBuffer

from .mapping import approach_point, entity_view, frontier_sectors, target_gap, wrap
from .planning import CROP_STEP, Planner, disc_window
from .decision_records import DecisionLog
from .recorded_stage import stage_arrays
from .records import ActionLog, episode_record
from .settings import AgentSettings

__all__ = ["EpisodeJob", "EpisodeOutcome", "BatchAgent", "SCAN", "NAVIGATE", "JUDGE", "RECOVER"]

SCAN, NAVIGATE, JUDGE, RECOVER = "scan", "navigate", "judge", "recover"


@dataclasses.dataclass(frozen=True)
class EpisodeJob:
    """One episode to run: ``key`` "scene/episode" (it also seeds the episode's reasoning and
    judge, so a sweep's points of one episode share it), its house
    (a ``Scene``, or a function that loads it: the agent's ``ScenePool`` loads a house once, when
    an episode first needs it), its own seed (every random stream of the episode derives from it)
    and its planner hyperparameters (None: the agent's; a sweep gives each point's)."""

    key: str
    episode: Episode
    scene: Scene | Callable[[], Scene]
    seed: int
    params: PlannerParams | None = None

    def load_scene(self) -> Scene:
        return self.scene if isinstance(self.scene, Scene) else self.scene()


@dataclasses.dataclass
class EpisodeOutcome:
    """A finished episode: its record (metrics and what happened), the path, for the first
    decision of sampled episodes the value layers, and, when asked for, every stage decision
    (``decision_records.DecisionLog.arrays``)."""

    job: EpisodeJob
    record: dict
    trajectory: np.ndarray  # f32[T, 2] world (x, y)
    snapshot: dict | None = None
    decisions: dict | None = None


@dataclasses.dataclass
class _Slot:
    """One slot's episode bookkeeping (host side)."""

    job: EpisodeJob
    house: int  # its scene's slot in the pool
    scene: Scene
    main: tuple[int, ...]
    sub: tuple[int, ...]
    phase: str = SCAN
    todo: int = 0  # scan turns left, or recovery steps left
    stage: int = 0
    stage_steps: int = 0
    needs_stage: bool = False
    mode: str = "explore"
    target: int = -1  # GSSL slot of the find-mode target
    goal_far: bool = True  # g_mid was beyond replan_radius when planned
    unfinished: bool = False  # the explore stage ran out of steps before g_mid
    kept: int = 0  # stages in a row that kept their g_mid
    judge_turns: int = 0
    judge_steps: int = 0
    judge_attempts: int = 0
    blocked: int = 0  # steps in a row the local plan was blocked
    stuck_from: np.ndarray | None = None
    stuck_count: int = 0
    recovery_turn: int = TURN_LEFT
    fallbacks: list = dataclasses.field(default_factory=list)
    positions: list = dataclasses.field(default_factory=list)
    rng: np.random.Generator | None = None
    snapshot: dict | None = None
    want_snapshot: bool = False
    log: ActionLog | None = None
    decisions: DecisionLog | None = None  # every stage decision, when the run records them
    direction: str = ""  # the latest explore direction
    verdict: str = ""  # the judge's latest answer
    value: np.ndarray | None = None  # the current stage's fused value map, when observed
    # its stage decision in flight (a backend with submit): (the future Decision, the entity
    # view it was asked on); the slot holds still until it is planned
    pending: tuple[concurrent.futures.Future, object] | None = None


class BatchAgent:
    """B slots of the MVP-Nav loop; the houses of the episodes in flight live in ``pool``.

    Every slot's map spans its own house's raster grid padded to whole stage crops (``extent``,
    sides in steps of ``CROP_STEP``), stored in the leading corner of arrays as large as the
    largest such map so far, so an episode's maps, plans and records do not depend on the houses
    beside it.

    Args:
      settings: the loop's settings.
      geometry, segmentation: perception backends (``perception.backends.make_backends``).
      reasoner: a ``perception.reasoning.Reasoner``.
      batch_size: B.
      camera: the camera (at the protocol's height).
      pool: the resident scenes (default: B + 1 slots, a house per slot and the next one).
      cell_size: metres per map cell, the houses' (for the default pool).
    """

    def __init__(self, settings: AgentSettings, geometry, segmentation, reasoner: Reasoner,
                 batch_size: int, camera: CameraConfig | None = None,
                 pool: ScenePool | None = None, cell_size: float = 0.05):
        self.settings = settings
        self.geometry, self.segmentation, self.reasoner = geometry, segmentation, reasoner
        self.B = B = batch_size
        self.camera = camera or settings.protocol.camera()
        self.sim_config = settings.protocol.sim_config()
        self.pool = pool or ScenePool(B + 1, B, cell_size)
        self.cell = self.pool.cell_size
        self.shape = (0, 0)  # the maps' storage: the largest slot map so far
        self.planner = Planner(self.cell, B, float(settings.params.window_radius),
                               floor_check=settings.semantic_reprojection,
                               footprint=settings.protocol.agent_radius)
        # each slot's planner hyperparameters, leaves f32[B]: traced arguments of the kernels
        self.params = jax.tree_util.tree_map(lambda v: np.full(B, v, np.float32), settings.params)
        self.corner = np.zeros((B, 2), np.float32)  # each slot's map corner (its grid's origin)
        self.extent = np.ones((B, 2), np.int64)  # each slot's map shape (its grid's)
        self.slots: list[_Slot | None] = [None] * B
        # host arrays, as the maps: each step's inputs are uncommitted, so the simulator and the
        # renderer may run on several host devices
        sim = jax.vmap(reset)(jnp.zeros(B, jnp.int32), jnp.zeros((B, 2)), jnp.zeros(B))
        self.sim = jax.tree_util.tree_map(np.array, dataclasses.replace(sim, done=jnp.ones(B, bool)))
        self.perception = init(B, self.shape, np.zeros((B, 2), np.float32), self.cell,
                               capacity=settings.gssl_capacity)
        self.buffer = StageBuffer(settings.protocol.camera_height, batch_size=B,
                                  capacity=settings.stage_max_frames)
        self.kinds = torch.full((B, len(CATEGORIES)), G.NODE, dtype=torch.long)
        self._grow((1, 1))
        self.goal = np.zeros((B, 2), np.float32)
        self.obs = None  # the latest frame of every slot (numpy)
        self._blocked_plan = np.zeros(B, bool)  # this step's plan could not reach or saw no floor
        self._failed: list[EpisodeOutcome] = []  # episodes ended by an error, not yet returned
        self.traces: dict[str, int] = {}  # traces of the step per pool shape ("HxW")
        # called after every step with (slot, step_view(...)) for each busy slot: a replay's
        # video; None costs nothing
        self.observer: Callable[[int, dict], None] | None = None
        cam, cfg = self.camera, self.sim_config
        mapped = resolve_strategy() != "vmap"

        def advance(arrays, state: SimState, action):
            state = step(arrays, state, action, cfg)
            frame = lambda: render(arrays, state.scene, state.pose, cam,  # noqa: E731
                                   early_stop=mapped)
            if mapped:  # an episode over (a free slot's too) needs no frame: blank, not rendered
                blank = lambda: jax.tree_util.tree_map(  # noqa: E731
                    lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(frame))
                return state, jax.lax.cond(state.done, blank, frame)
            return state, frame()  # under vmap a cond would render anyway

        def counted(arrays, state, action):  # runs once per trace, i.e. per new pool shape
            key = "x".join(map(str, arrays.shape))
            self.traces[key] = self.traces.get(key, 0) + 1
            return batched(advance, in_axes=(None, 0, 0))(arrays, state, action)

        # episode by episode on each host device (mvpnav_jax.batched): rendering, most of a
        # step's time, then uses every core; the pool is an argument, never a constant
        self._advance = jax.jit(counted)

    def _grow(self, shape: tuple[int, int]) -> None:
        """Storage for maps of ``shape`` at least (padded at the high end; what is stored stays
        where it is, each map in its slot's leading corner)."""
        H, W = max(shape[0], self.shape[0]), max(shape[1], self.shape[1])
        if (H, W) == self.shape:
            return
        B = self.B
        pad = lambda a, fill: np.pad(a, ((0, 0), (0, H - a.shape[1]), (0, W - a.shape[2])),  # noqa: E731
                                     constant_values=fill)
        if not hasattr(self, "obstacle"):
            self.obstacle = np.zeros((B, H, W), bool)  # inflated, with collisions: the planner's
            self.occupied = np.zeros((B, H, W), bool)  # seen obstacle cells, not inflated
            self.unknown = np.ones((B, H, W), bool)
            self.collision = np.zeros((B, H, W), bool)
            # host arrays: uncommitted inputs let the planner place them on any host device
            self.field = np.full((B, H, W), np.inf, np.float32)
        else:
            self.obstacle, self.occupied = pad(self.obstacle, False), pad(self.occupied, False)
            self.unknown, self.collision = pad(self.unknown, True), pad(self.collision, False)
            self.field = pad(self.field, np.inf)
        occ = self.perception.occupancy

        def grow(t: torch.Tensor) -> torch.Tensor:
            out = t.new_zeros((B, H, W))
            out[:, :t.shape[1], :t.shape[2]] = t
            return out

        self.perception.occupancy = dataclasses.replace(
            occ, obstacle=grow(occ.obstacle), floor=grow(occ.floor), clear=grow(occ.clear),
            explored=grow(occ.explored))
        self.shape = (H, W)

    def _view(self, b: int) -> tuple[slice, slice]:
        """Slot ``b``'s map within the storage: ``self.obstacle[b][self._view(b)]``."""
        return slice(0, int(self.extent[b, 0])), slice(0, int(self.extent[b, 1]))

    def _maps(self, b: int, *names: str) -> list[np.ndarray]:
        """Views of slot ``b``'s maps ``names`` (``obstacle``, ``unknown``, ...), its own shape."""
        view = self._view(b)
        return [getattr(self, name)[b][view] for name in names]

    # ------------------------------------------------------------------ slots

    def free_slots(self) -> list[int]:
        """Slots without an episode."""
        return [b for b, s in enumerate(self.slots) if s is None]

    @property
    def busy(self) -> bool:
        """Whether a slot holds an episode, or an episode an error ended awaits ``step``."""
        return bool(self._failed) or any(s is not None for s in self.slots)

    def start(self, slot: int, job: EpisodeJob, snapshot: bool = False,
              decisions: bool = False) -> None:
        """Begin ``job`` in ``slot`` (free); ``snapshot`` keeps its first value map,
        ``decisions`` every stage decision (``EpisodeOutcome.decisions``). An error ends the
        episode at once (the next ``step`` returns its record)."""
        try:
            self._start(slot, job, snapshot, decisions)
        except Exception as error:  # noqa: BLE001 (the episode's record names it)
            s, self.slots[slot] = self.slots[slot], None
            self.sim.done[slot] = True
            if s is not None:
                self.pool.release(s.house)
            self._failed.append(EpisodeOutcome(job, self._error_record(job, s, "start", error),
                                               np.zeros((0, 2), np.float32)))

    def _start(self, slot: int, job: EpisodeJob, snapshot: bool, decisions: bool = False) -> None:
        ep = job.episode
        params = self._params_of(job)
        house = self.pool.acquire(ep.scene_id, job.load_scene)
        scene = self.pool.scene(house)
        try:
            spec = self.reasoner.parse_goal(ep.object_category)
        except Exception:
            self.pool.release(house)
            raise
        s = _Slot(job=job, house=house, scene=scene, main=spec.main, sub=spec.sub,
                  todo=self.settings.turns_per_scan, rng=np.random.default_rng(job.seed),
                  want_snapshot=snapshot,
                  log=ActionLog(), decisions=DecisionLog() if decisions else None)
        s.positions.append(np.asarray(ep.start_position, np.float32))
        self.slots[slot] = s
        for row, value in zip(jax.tree_util.tree_leaves(self.params),
                              jax.tree_util.tree_leaves(params)):
            row[slot] = value
        # the map: the house's grid padded to whole crops, so stage solves compile for a few
        # shapes whatever the houses' sizes
        extent = tuple(bucket(n, CROP_STEP) for n in scene.grid.shape)
        self._grow(extent)
        self.corner[slot] = scene.grid.origin
        self.extent[slot] = extent
        fresh = reset(jnp.int32(house), jnp.asarray(ep.start_position, jnp.float32),
                      jnp.float32(ep.start_yaw))
        for field in dataclasses.fields(self.sim):
            getattr(self.sim, field.name)[slot] = np.asarray(getattr(fresh, field.name))
        rows = torch.tensor([slot])
        reset_rows(self.perception, rows, torch.as_tensor(self.corner[slot][None]))
        self.buffer.reset(torch.arange(self.B) == slot)
        self.kinds[slot] = G.goal_kinds([spec.main], [spec.sub])[0]
        self.obstacle[slot], self.unknown[slot], self.collision[slot] = False, True, False
        self.occupied[slot] = False
        self.field[slot] = np.inf
        self.goal[slot] = 0.0

    def _params_of(self, job: EpisodeJob) -> PlannerParams:
        """The job's planner hyperparameters (the agent's when it names none). The window radius
        fixes a compiled shape (``Planner``), so a job may not change it."""
        params = job.params if job.params is not None else self.settings.params
        if float(params.window_radius) != float(self.settings.params.window_radius):
            raise ValueError(f"episode {job.key}: window_radius {float(params.window_radius)} "
                             f"differs from the agent's {float(self.settings.params.window_radius)}"
                             " (it fixes a compiled shape: run it on an agent of its own)")
        return params

    def _rows_params(self, rows) -> PlannerParams:
        """The planner hyperparameters of slots ``rows``, leaves f32[E]."""
        rows = np.asarray(rows, np.int64)
        return jax.tree_util.tree_map(lambda x: x[rows], self.params)

    # ------------------------------------------------------------------ the loop

    def step(self) -> list[EpisodeOutcome]:
        """One action for every busy slot; returns the episodes that ended."""
        if not any(s is not None for s in self.slots):
            finished, self._failed = self._failed, []
            return finished
        staged = [b for b, s in enumerate(self.slots) if s is not None and s.needs_stage
                  and s.phase == NAVIGATE and s.pending is None]
        if staged:
            self._end_stages(staged)
        self._plan_decided()
        if not any(s is not None for s in self.slots):  # every slot failed its stage
            finished, self._failed = self._failed, []
            return finished
        # a judge scan or a recovery that fills the buffer: its frames go to the map, the plan
        # waits for the phase's end
        full = [b for b, s in enumerate(self.slots)
                if s is not None and s.phase != NAVIGATE and bool(self.buffer.full[b])]
        if full:
            self._perceive(full)
        poses = self._world_poses()
        local = self._local(poses)
        plan = None
        self._blocked_plan = np.zeros(self.B, bool)
        if any(s is not None and s.phase == NAVIGATE for s in self.slots):
            plan = self.planner.step(self.obstacle, self.field, self.goal, local, self.params,
                                     self._camera(), self.extent)
            plan_action = np.asarray(plan.action)
            self._blocked_plan = ~(np.asarray(plan.local_reachable) & np.asarray(plan.floor_ok))
        actions = np.full(self.B, STOP, np.int32)
        for b, s in enumerate(self.slots):
            if s is not None and s.pending is None:
                try:
                    actions[b] = self._action(b, s, local[b], plan_action[b] if plan else STOP)
                except Exception as error:  # noqa: BLE001
                    self._failed.append(self._fail(b, "action", error))
        for b, s in self._moving():
            s.log.actions.append(int(actions[b]))
        held = [b for b, s in enumerate(self.slots) if s is not None and s.pending is not None]
        self.sim.done[held] = True  # held still: the simulator leaves a done episode as it is
        kept = jax.tree_util.tree_map(lambda x: x[held], self.obs) if held else None
        sim, obs = self._advance(self.pool.arrays, self.sim, actions)
        self.sim = jax.tree_util.tree_map(np.array, sim)
        self.obs = jax.tree_util.tree_map(np.array, obs)  # writable copies, for torch
        if held:  # as they were: their last frame, not the blank of a done slot
            self.sim.done[held] = False
            for now, before in zip(jax.tree_util.tree_leaves(self.obs),
                                   jax.tree_util.tree_leaves(kept)):
                now[held] = before
        if self.observer is not None:
            for b, s in self._moving():
                self.observer(b, self._step_view(b, s, plan))
        return self._after_step(actions)

    def _moving(self) -> list[tuple[int, _Slot]]:
        """(slot, its bookkeeping) of the busy slots that are not waiting for a decision."""
        return [(b, s) for b, s in enumerate(self.slots) if s is not None and s.pending is None]

    def _step_view(self, b: int, s: _Slot, plan) -> dict:
        """What slot ``b`` held after its latest step, world frame (copies): the frame (``rgb``
        u8[h, w, 3], ``K``, ``camera_pose``), ``pose`` (x, y, yaw), its own map's ``obstacle``
        and ``unknown`` bool[h_m, w_m] with ``corner`` and ``cell``, ``goal`` (g_mid),
        ``short_term_goal`` (None off NAVIGATE), the stage's fused ``value`` map (None before the
        first), the GSSL's ``entities`` (center f32[n, 3], size f32[n, 3], yaw f32[n], label
        i64[n], score f32[n]) and the caption's ``step``, ``action``, ``phase``, ``mode``,
        ``direction``, ``stage``, ``verdict``, ``collided``, ``collisions``."""
        corner = self.corner[b]
        obstacle, unknown = (m.copy() for m in self._maps(b, "obstacle", "unknown"))
        g = self.perception.gssl
        valid = g.valid[b].numpy() & ~g.suppressed[b].numpy()
        short = (np.asarray(plan.short_term_goal)[b] + corner
                 if plan is not None and s.phase == NAVIGATE else None)
        return {
            "rgb": self.obs.rgb[b].copy(), "K": self.obs.K[b].copy(),
            "camera_pose": self.obs.camera_pose[b].copy(),
            "pose": self._world_poses()[b], "obstacle": obstacle, "unknown": unknown,
            "corner": corner.copy(), "cell": self.cell, "goal": self.goal[b] + corner,
            "short_term_goal": short, "value": s.value,
            "entities": {"center": g.center[b][valid].numpy(), "size": g.size[b][valid].numpy(),
                         "yaw": g.yaw[b][valid].numpy(), "label": g.label[b][valid].numpy(),
                         "score": g.score[b][valid].numpy()},
            "step": len(s.log.actions), "action": s.log.actions[-1], "phase": s.phase,
            "mode": s.mode, "direction": s.direction, "stage": s.stage, "verdict": s.verdict,
            "collided": bool(self.sim.collided[b]), "collisions": int(self.sim.collisions[b]),
        }

    def _action(self, b: int, s: _Slot, pose: np.ndarray, planned: int) -> int:
        """The slot's action this step (phase logic)."""
        cfg = self.settings
        if s.phase == SCAN:
            s.todo -= 1
            if s.todo <= 0:
                s.phase, s.needs_stage = NAVIGATE, True
            return TURN_LEFT
        if s.phase == RECOVER:
            s.todo -= 1
            if s.todo <= 0:
                s.phase, s.needs_stage = NAVIGATE, True
            return MOVE_FORWARD if s.todo < 2 else s.recovery_turn
        if s.phase == NAVIGATE and s.mode == "find" and s.target >= 0:
            if self._target_gap(b, s, pose) <= cfg.judge_radius:
                s.phase, s.judge_turns, s.judge_steps = JUDGE, 0, 0
        if s.phase == JUDGE:
            return self._judge(b, s, pose)
        if planned == STOP:  # g_mid reached: the next stage plans anew; look around meanwhile
            s.needs_stage = True
            return TURN_LEFT
        return int(planned)

    def _judge(self, b: int, s: _Slot, pose: np.ndarray) -> int:
        """Face the target, then verify it: STOP, or suppress it and explore on."""
        if s.target < 0:  # the target was pruned from the GSSL meanwhile
            s.phase, s.mode, s.needs_stage = NAVIGATE, "explore", True
            return TURN_LEFT
        center = self.perception.gssl.center[b, s.target].numpy()[:2] - self._corner(b)
        err = float(wrap(math.atan2(center[1] - pose[1], center[0] - pose[0]) - pose[2]))
        cfg = self.settings
        if abs(err) > cfg.turn_angle / 2 and s.judge_turns < cfg.judge_max_turns:
            s.judge_turns += 1
            return TURN_LEFT if err > 0 else TURN_RIGHT
        # the last steps toward it while the agent's own map is free ahead: a stop at the edge of
        # judge_radius can fall outside the goal's view points
        if (s.judge_steps < cfg.judge_max_steps and self._target_gap(b, s, pose) > cfg.judge_stop_gap
                and self._clear_ahead(b, pose)):
            s.judge_steps += 1
            return MOVE_FORWARD
        rgb, category = self._judge_frames(b)
        verdict = self.reasoner.verify(JudgeRequest(
            episode_key=s.job.key, attempt=s.judge_attempts, goal=self._goal_spec(s),
            label=int(self.perception.gssl.label[b, s.target]),
            evidence=self._evidence(s, category), images=rgb))
        s.judge_attempts += 1
        s.verdict = "confirmed" if verdict.confirmed else "rejected"
        if verdict.fallback:
            s.fallbacks.append(verdict.fallback)
        if verdict.confirmed:
            return STOP
        rows = torch.zeros(self.B, self.perception.gssl.valid.shape[1], dtype=torch.bool)
        rows[b, s.target] = True
        self.perception.gssl = G.suppress(self.perception.gssl, rows)
        s.phase, s.mode, s.target, s.needs_stage = NAVIGATE, "explore", -1, True
        return TURN_LEFT

    def _clear_ahead(self, b: int, pose: np.ndarray) -> bool:
        """Whether one forward step stays off the obstacles of the agent's map."""
        step_ = self.settings.protocol.forward_step
        t = np.linspace(0.0, step_, max(2, int(np.ceil(step_ / (0.5 * self.cell))) + 1))
        xy = pose[:2] + t[:, None] * np.array([math.cos(pose[2]), math.sin(pose[2])])
        i, j = (xy[:, 1] / self.cell).astype(int), (xy[:, 0] / self.cell).astype(int)
        H, W = self.extent[b]
        inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        return bool(inside.all() and not self.obstacle[b, i, j].any())

    def _judge_frames(self, b: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The frames the judge looks at: slot ``b``'s latest ``judge_frames`` frames (the current
        one when its stage buffer was just taken), RGB u8[T, h, w, 3] and the renderer's
        categories i32[T, h, w] (for the simulated judge only); (None, None) before any frame."""
        if int(self.buffer.count[b]) > 0:
            n = self.settings.judge_frames
            return (self.buffer.latest(b, "rgb", n).numpy(),
                    self.buffer.latest(b, "category", n).numpy())
        if self.obs is None:
            return None, None
        return self.obs.rgb[b][None], self.obs.category[b][None]

    @staticmethod
    def _evidence(s: _Slot, category: np.ndarray | None) -> float:
        """SIMULATION STAND-IN for what a VLM sees in the judge frames: the largest fraction of a
        frame's pixels that truly show the goal category (from the renderer)."""
        if category is None:
            return 0.0
        return float(np.isin(category, s.main).mean(axis=(1, 2)).max())

    def _after_step(self, actions: np.ndarray) -> list[EpisodeOutcome]:
        """Frames into the stage buffers, collisions into the maps, stage and episode ends."""
        active = torch.tensor([s is not None and s.pending is None for s in self.slots])
        o = self.obs
        self.buffer.add(torch.from_numpy(o.rgb), torch.from_numpy(o.camera_pose), active,
                        depth=torch.from_numpy(o.depth), category=torch.from_numpy(o.category),
                        instance=torch.from_numpy(o.instance), K=torch.from_numpy(o.K))
        poses = self._world_poses()
        local = self._local(poses)
        collided = np.asarray(self.sim.collided)
        done = np.asarray(self.sim.done)
        finished, self._failed = self._failed, []
        for b, s in enumerate(self.slots):
            if s is None or s.pending is not None:
                continue
            try:
                outcome = self._after_slot_step(b, s, poses[b], local[b], bool(collided[b]),
                                                bool(done[b]))
            except Exception as error:  # noqa: BLE001
                outcome = self._fail(b, "step", error)
            if outcome is not None:
                finished.append(outcome)
        return finished

    def _after_slot_step(self, b: int, s: _Slot, pose: np.ndarray, local: np.ndarray,
                         collided: bool, done: bool) -> EpisodeOutcome | None:
        """One slot's bookkeeping after a step: its record when the episode ended, else None."""
        cfg = self.settings
        s.positions.append(pose[:2].copy())
        if done:
            return self._finish(b, s)
        if collided:
            self._mark_collision(b, local)
        if s.phase != NAVIGATE:
            return None
        if collided and self._blocked(b, self.goal[b]):
            s.needs_stage = True  # the collision closed g_mid: the steps would push into it
        s.stage_steps += 1
        gap = float(np.hypot(*(local[:2] - self.goal[b])))
        entering = s.goal_far and gap <= float(self.params.replan_radius[b])
        if entering and s.mode == "explore" and s.stage_steps >= cfg.min_stage_steps:
            s.needs_stage = True
        elif s.stage_steps >= cfg.stage_max_steps or bool(self.buffer.full[b]):
            # still on its way to g_mid (in explore mode, to a goal it may keep)
            s.needs_stage, s.unfinished = True, s.mode == "explore"
        s.blocked = s.blocked + 1 if self._blocked_plan[b] else 0
        if cfg.blocked_steps and s.blocked >= cfg.blocked_steps:
            s.needs_stage, s.blocked = True, 0
        if cfg.replan_every_step:
            s.needs_stage = True
        self._check_stuck(b, s, local)
        return None

    def _check_stuck(self, b: int, s: _Slot, pose: np.ndarray) -> None:
        """Start a recovery after ``stuck_steps`` steps without ``stuck_distance`` of progress."""
        cfg = self.settings
        if s.stuck_from is None:
            s.stuck_from, s.stuck_count = pose[:2].copy(), 0
            return
        s.stuck_count += 1
        if s.stuck_count < cfg.stuck_steps:
            return
        moved = float(np.hypot(*(pose[:2] - s.stuck_from)))
        s.stuck_from, s.stuck_count = pose[:2].copy(), 0
        if moved < cfg.stuck_distance:
            s.phase, s.todo = RECOVER, cfg.recovery_steps
            s.recovery_turn = TURN_LEFT if s.rng.random() < 0.5 else TURN_RIGHT
            s.needs_stage, s.unfinished = False, False

    def _blocked(self, b: int, point: np.ndarray) -> bool:
        """Whether the map-frame ``point`` lies on an obstacle cell of slot ``b``'s planner map."""
        H, W = self.extent[b]
        i, j = int(point[1] / self.cell), int(point[0] / self.cell)
        return bool(0 <= i < H and 0 <= j < W and self.obstacle[b, i, j])

    def _mark_collision(self, b: int, pose: np.ndarray) -> None:
        """Mark where the agent tried to go as an obstacle in its own map (the robot felt it)."""
        step_ = self.settings.protocol.forward_step
        ahead = pose[:2] + step_ * np.array([math.cos(pose[2]), math.sin(pose[2])])
        r = self.settings.collision_radius + self.settings.protocol.agent_radius
        disc = disc_window(tuple(self.extent[b]), ahead, r, self.cell)
        if disc is None:
            return
        window, x, y = disc
        near = np.hypot(x - ahead[0], y - ahead[1]) <= r
        # never under the agent itself: its own cell stays free so it can turn away
        near &= np.hypot(x - pose[0], y - pose[1]) > self.settings.protocol.agent_radius
        self.collision[b][window] |= near
        self.obstacle[b][window] |= near

    # ------------------------------------------------------------------ stages

    def _end_stages(self, rows: list[int]) -> None:
        """Perception, reasoning and a stage plan for the slots ``rows``."""
        cfg = self.settings
        have = self.buffer.count[rows] > 0
        if bool(have.any()):
            self._perceive([r for r, h in zip(rows, have.tolist()) if h])
            rows = [b for b in rows if self.slots[b] is not None]  # less those it failed
            if not rows:
                return
        for b in rows:  # each on its own map: the inflation stops at its edge
            seen = occupancy.crop(select_rows(self.perception.occupancy, torch.tensor([b])),
                                  tuple(self.extent[b]))
            obstacle, unknown, _ = occupancy.planner_inputs(seen, cfg.protocol.agent_radius)
            view = self._view(b)
            self.occupied[b][view] = occupancy.occupied_cells(seen)[0].numpy()
            self.obstacle[b][view] = obstacle[0].numpy() | self.collision[b][view]
            self.unknown[b][view] = unknown[0].numpy()
        poses = self._local(self._world_poses())[rows]
        submit = getattr(self.reasoner, "submit", None)
        if submit is None:
            self._plan_stages(self._decide(rows, poses))
            return
        for k, b in enumerate(rows):  # asked now, planned when answered (_plan_decided)
            try:
                view = entity_view(self.perception.gssl, b, self._corner(b))
                self.slots[b].pending = submit([self._query(b, poses[k], view)])[0], view
            except Exception as error:  # noqa: BLE001
                self._failed.append(self._fail(b, "reasoning", error))

    def _plan_decided(self) -> None:
        """Plan the stages of the slots whose decisions came back; while every busy slot waits
        for one, wait for the first."""
        while True:
            busy = [b for b, s in enumerate(self.slots) if s is not None]
            waiting = [b for b in busy if self.slots[b].pending is not None]
            if not waiting:
                return
            if len(waiting) == len(busy):  # no slot can step: wait for the first answer
                concurrent.futures.wait([self.slots[b].pending[0] for b in waiting],
                                        return_when=concurrent.futures.FIRST_COMPLETED)
            decided = {}
            for b in waiting:
                s = self.slots[b]
                future, view = s.pending
                if not future.done():
                    continue
                s.pending = None
                try:
                    decided[b] = view, future.result()
                except Exception as error:  # noqa: BLE001
                    self._failed.append(self._fail(b, "reasoning", error))
            if decided:
                self._plan_stages(decided)
            if decided or len(waiting) < len(busy):  # else every answer so far failed
                return

    def _plan_stages(self, decided: dict) -> None:
        """The stage plans of the slots ``decided`` ({slot: (its entity view, its Decision)})."""
        cfg = self.settings
        rows = sorted(decided)
        poses = self._local(self._world_poses())[rows]
        scores = torch.full(self.perception.gssl.score.shape, math.nan)
        scored = torch.zeros_like(scores, dtype=torch.bool)
        aims = {}  # slot: (heading, explore, goal, use_goal) of its stage plan
        for k, b in enumerate(rows):
            if b not in decided:
                continue
            try:
                aims[b] = self._aim(b, poses[k], *decided[b], scores, scored)
            except Exception as error:  # noqa: BLE001
                scored[b] = False
                self._failed.append(self._fail(b, "reasoning", error))
        keep = [k for k, b in enumerate(rows) if b in aims]
        self.perception.gssl = G.set_scores(self.perception.gssl, scores, scored)
        if not keep:
            return
        rows, poses = [rows[k] for k in keep], poses[keep]
        headings, explore, goal, use_goal = (np.array(x, dtype) for x, dtype in zip(
            zip(*(aims[b] for b in rows)), (np.float32, np.float32, np.float32, bool)))
        entities = G.to_entities(select_rows(self.perception.gssl, torch.tensor(rows)),
                                 cfg.planner_entities)
        goals, has_goal, fields = self.planner.stage(
            [self._maps(b, "obstacle")[0] for b in rows], [self._maps(b, "unknown")[0] for b in rows],
            entities, poses, headings, explore, goal, use_goal, self._rows_params(rows))
        self._uninflated_where_cut_off(rows, entities, poses, headings, explore, goal, use_goal,
                                       goals, has_goal, fields)
        for k, b in enumerate(rows):
            s = self.slots[b]
            self.field[b][self._view(b)] = fields[k]
            self.goal[b] = goals[k]
            s.goal_far = float(np.hypot(*(goals[k] - poses[k, :2]))) > float(
                self.params.replan_radius[b])
            s.needs_stage, s.stage_steps = False, 0
            s.log.stage_starts.append(len(s.log.actions))
            if s.decisions is not None:
                self._record_decision(b, k, s, entities, poses[k], headings[k], explore[k],
                                      goal[k], use_goal[k], goals[k], has_goal[k])
            if not has_goal[k]:  # nothing to go to: wander, then look again
                s.phase, s.todo = RECOVER, cfg.recovery_steps
                s.recovery_turn = TURN_LEFT if s.rng.random() < 0.5 else TURN_RIGHT
            wants_snapshot = s.want_snapshot and s.snapshot is None
            if wants_snapshot or self.observer is not None:
                inputs, plan = self._stage_layers(b, k, entities, poses[k], headings[k],
                                                  explore[k], goal[k], use_goal[k])
                if wants_snapshot:
                    s.snapshot = self._snapshot(b, inputs, plan)
                if self.observer is not None:
                    s.value = np.asarray(plan.layers.total)

    def _record_decision(self, b, k, s: _Slot, entities, pose, heading, explore, goal, use_goal,
                         g_mid, has_goal) -> None:
        """Slot ``b``'s stage plan into its decision log: the maps it was planned on (relaxed
        where ``_uninflated_where_cut_off`` relaxed them), its row ``k`` of ``entities``."""
        obstacle, unknown = self._maps(b, "obstacle", "unknown")
        s.decisions.add(stage=s.stage, step=len(s.log.actions), obstacle=obstacle,
                        unknown=unknown,
                        entities=jax.tree_util.tree_map(lambda x: np.asarray(x)[k], entities),
                        pose=pose, heading=heading, explore=explore, goal=goal,
                        use_goal=use_goal, mode=s.mode, g_mid=g_mid, has_goal=has_goal,
                        params=jax.tree_util.tree_map(lambda x: x[b], self.params))

    def _decide(self, rows: list[int], poses: np.ndarray) -> dict:
        """The reasoning backend's decisions for the slots ``rows`` (map-frame ``poses`` f32[E, 3]):
        {slot: (its entity view, its Decision)}. One batched call; if it raises, one call per
        slot, and a slot whose call raises ends its episode (absent from the result)."""
        views = [entity_view(self.perception.gssl, b, self._corner(b)) for b in rows]
        try:
            decisions = self.reasoner.decide([self._query(b, poses[k], views[k])
                                              for k, b in enumerate(rows)])
            return {b: (views[k], d) for k, (b, d) in enumerate(zip(rows, decisions))}
        except Exception:  # noqa: BLE001 (retried slot by slot, which names the episode)
            pass
        decided = {}
        for k, b in enumerate(rows):
            try:
                decided[b] = views[k], self.reasoner.decide([self._query(b, poses[k], views[k])])[0]
            except Exception as error:  # noqa: BLE001
                self._failed.append(self._fail(b, "reasoning", error))
        return decided

    def _aim(self, b: int, pose: np.ndarray, view, d, scores: torch.Tensor,
             scored: torch.Tensor) -> tuple[float, float, np.ndarray, bool]:
        """Slot ``b``'s decision ``d`` on its entity ``view`` applied: its scores into ``scores``
        and ``scored`` [B, N], its mode and target; returns the stage plan's (heading, explore
        gate, approach point (x, y), whether the point replaces the argmax)."""
        cfg, s = self.settings, self.slots[b]
        if len(view.slot):
            scores[b, view.slot] = torch.from_numpy(np.asarray(d.scores, np.float32))
            scored[b, view.slot] = True
        if d.fallback:
            s.fallbacks.append(d.fallback)
        s.mode = d.mode if d.target >= 0 or d.mode == "explore" else "explore"
        s.target = int(view.slot[d.target]) if s.mode == "find" else -1
        goal, use_goal = np.zeros(2, np.float32), False
        if s.mode == "find":
            center = view.center[d.target]
            heading, explore = math.atan2(center[1] - pose[1], center[0] - pose[0]), 0.0
            point = approach_point(*self._maps(b, "obstacle", "occupied"), pose, center,
                                   view.size[d.target], float(self.perception.gssl.yaw[b, s.target]),
                                   0.7 * cfg.judge_radius, self.cell)
            if point is not None:
                goal, use_goal = point, True
        else:
            heading = pose[2] + DIRECTION_OFFSETS[DIRECTIONS.index(d.direction)]
            explore = 1.0
            s.direction = d.direction
            if self._keeps_goal(b, s):
                goal, use_goal = self.goal[b], True
        s.kept = s.kept + 1 if use_goal and s.mode == "explore" else 0
        s.unfinished = False
        return heading, explore, goal, use_goal

    def _uninflated_where_cut_off(self, rows, entities, poses, headings, explore, goal, use_goal,
                                  goals, has_goal, fields) -> None:
        """Re-plan the stages whose field does not reach the agent on its map without the
        agent-radius inflation (seen obstacles and collisions), then, if still cut off, without
        the collisions too: the inflation of a few noisy points can close a doorway the agent came
        through, and collisions in several directions can ring it in, cutting it off from g_mid;
        the steps would then push into the walls. Such a slot steps on the map that reaches it
        until its next stage. ``goals``, ``has_goal`` [E, ...] and the E ``fields`` are updated
        in place."""
        def occupied_and_collided(b):
            occupied, collision = self._maps(b, "occupied", "collision")
            return occupied | collision

        for relax in (occupied_and_collided, lambda b: self._maps(b, "occupied")[0].copy()):
            cut = [k for k in range(len(rows)) if not self._reaches(fields[k], poses[k])]
            if not cut:
                return
            relaxed = [relax(rows[k]) for k in cut]
            ents = jax.tree_util.tree_map(lambda x: np.asarray(x)[cut], entities)
            g, h, f = self.planner.stage(relaxed, [self._maps(rows[k], "unknown")[0] for k in cut],
                                         ents, poses[cut], headings[cut], explore[cut], goal[cut],
                                         use_goal[cut], self._rows_params([rows[k] for k in cut]))
            for n, k in enumerate(cut):
                if self._reaches(f[n], poses[k]):
                    goals[k], has_goal[k], fields[k] = g[n], h[n], f[n]
                    self.obstacle[rows[k]][self._view(rows[k])] = relaxed[n]

    def _reaches(self, field: np.ndarray, pose: np.ndarray) -> bool:
        """Whether ``field`` [H, W] is finite at the agent's cell or one beside it (the descent
        starts from any of them)."""
        H, W = field.shape
        i, j = int(pose[1] / self.cell), int(pose[0] / self.cell)
        near = field[max(i - 1, 0):min(i + 2, H), max(j - 1, 0):min(j + 2, W)]
        return bool(np.isfinite(near).any())

    def _keeps_goal(self, b: int, s: _Slot) -> bool:
        """Whether an explore stage that ran out of steps on its way to g_mid keeps that g_mid
        (at most ``keep_goal_stages`` times in a row): it is still free in the new map and still
        has unknown cells within ``keep_goal_unknown`` metres. Re-deciding every 30 steps, with
        directions relative to the agent's heading, sends it back and forth between far goals."""
        cfg = self.settings
        if not s.unfinished or s.kept >= cfg.keep_goal_stages:
            return False
        H, W = self.extent[b]
        obstacle, unknown = self._maps(b, "obstacle", "unknown")
        i, j = (self.goal[b, ::-1] / self.cell).astype(int)
        if not (0 <= i < H and 0 <= j < W) or obstacle[i, j]:
            return False
        r = int(math.ceil(cfg.keep_goal_unknown / self.cell))
        return bool(unknown[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1].any())

    def _perceive(self, rows: list[int]) -> None:
        """The stage's frames of ``rows`` through the backends into the map and the GSSL, one
        slot at a time: stacking slots pads their stages to the longest, and the reductions over
        padded frames (the scale fit's) round differently, so an episode's result would depend on
        the episodes beside it. Most stage ends come one at a time anyway. An error ends its
        episode (the slot is freed)."""
        for b in rows:
            try:
                self._perceive_one(b)
            except Exception as error:  # noqa: BLE001
                self._failed.append(self._fail(b, "perception", error))

    def _perceive_one(self, b: int) -> None:
        cfg = self.settings
        s = self.slots[b]
        frames, obs = self.buffer.take(torch.arange(self.B) == b)
        index = torch.tensor([b])
        stage = RenderedStage(
            depth=obs["depth"].float(), category=obs["category"].long(),
            instance=obs["instance"].long(), rgb=frames.rgb, K=obs["K"].float(),
            camera_pose=frames.cam_to_world.float(),
            episode_seed=torch.tensor([s.job.seed], dtype=torch.int64),
            stage_index=torch.tensor([s.stage], dtype=torch.int64))
        pred = self.geometry.predict(frames, stage)
        detections = self.segmentation.detect(frames, [[CATEGORIES[c] for c in s.main + s.sub]],
                                              stage)
        sub = select_rows(self.perception, index)
        sub.occupancy = occupancy.crop(sub.occupancy, tuple(self.extent[b]))
        detected_before = sub.gssl.valid.clone()
        sub, _ = stage_update(sub, frames, pred, detections, self.kinds[index],
                              min_baseline=cfg.min_baseline, iou_threshold=cfg.iou_threshold,
                              occupancy_stride=cfg.occupancy_stride, map_range=cfg.map_range,
                              free_space=cfg.free_space)
        if cfg.exploration_memory:  # the paper's eta: 0.5 once detected in an earlier stage
            sub.gssl = G.mark_explored(sub.gssl, detected_before)
        sub.gssl, new_slot = G.prune(sub.gssl, sub.frames_seen, max_age=cfg.stage_max_frames)
        if s.target >= 0:
            s.target = int(new_slot[0, s.target])
            if s.target < 0:
                s.mode = "explore"
        write_rows(self.perception, index, sub)
        s.stage += 1

    def _query(self, b: int, pose: np.ndarray, view) -> StageQuery:
        """The reasoning backend's question for slot ``b``: its goal, pose (map frame), confirmed
        entities ``view``, frontier per explore direction and the GSSL JSON."""
        s = self.slots[b]
        world_pose = pose + np.r_[self._corner(b), 0.0]
        return StageQuery(
            episode_key=s.job.key, stage=s.stage, goal=self._goal_spec(s), pose=pose,
            entities=view,
            frontier=frontier_sectors(*self._maps(b, "obstacle", "unknown"), pose,
                                      np.asarray(DIRECTION_OFFSETS), self.cell),
            gssl_json=gssl_json(self.perception.gssl, b, world_pose))

    def _goal_spec(self, s: _Slot) -> GoalSpec:
        return GoalSpec(goal=s.job.episode.object_category, main=s.main, sub=s.sub)

    def _stage_layers(self, b, k, entities, pose, heading, explore, goal, use_goal) -> tuple:
        """Slot ``b``'s stage plan again on its own map, with its value layers (``k``: its row
        in the stage's ``entities``): (the inputs, as ``planner.layers`` takes them; the plan)."""
        inputs = (*self._maps(b, "obstacle", "unknown"),
                  jax.tree_util.tree_map(lambda x: x[k], entities), pose, heading, explore, goal,
                  use_goal, jax.tree_util.tree_map(lambda x: x[b], self.params))
        return inputs, self.planner.layers(*inputs)

    def _snapshot(self, b: int, inputs: tuple, plan) -> dict:
        """The value layers of slot ``b``'s first decision, for the report's figure, and the
        stage's ``inputs`` (``_stage_layers``) to plan it again (``recorded_stage.stage_arrays``)."""
        layers = {name: np.asarray(v) for name, v in plan.layers._asdict().items()}
        return {**layers, **stage_arrays(*inputs), "pose": inputs[3].copy(),
                "goal": np.asarray(plan.goal), "origin": np.zeros(2, np.float32),
                "cell_size": self.cell,
                "title": f"{self.slots[b].job.key}: {self.slots[b].job.episode.object_category}"}

    # ------------------------------------------------------------------ ends

    def _fail(self, b: int, where: str, error: Exception) -> EpisodeOutcome:
        """End slot ``b``'s episode for ``error`` raised in its ``where`` part: the record names
        it, the slot is freed (its simulator state marked done, so it is not rendered)."""
        s = self.slots[b]
        self.slots[b] = None
        self.sim.done[b] = True
        self.pool.release(s.house)
        trajectory = np.stack(s.positions) if s.positions else np.zeros((0, 2), np.float32)
        return EpisodeOutcome(s.job, self._error_record(s.job, s, where, error, b), trajectory)

    def _error_record(self, job: EpisodeJob, s: _Slot | None, where: str, error: Exception,
                      b: int | None = None) -> dict:
        """The record of an episode an error ended: no metrics, what it had done, and the
        error with the line that raised it."""
        raised = traceback.extract_tb(error.__traceback__)
        at = f" ({Path(raised[-1].filename).name}:{raised[-1].lineno})" if raised else ""
        ep = job.episode
        so_far = {} if b is None else {name: getattr(self.sim, name)[b].item()
                                       for name in ("num_steps", "path_length", "collisions")}
        log = (s.log.fields(ep, self.sim.position[b], self.sim.yaw[b])
               if s is not None and b is not None else None)
        return episode_record(
            ep.episode_id, ep.scene_id, ep.object_category, ep.geodesic_distance, **so_far,
            error=f"{where}: {type(error).__name__}: {error}{at}", stages=s.stage if s else 0,
            judge_attempts=s.judge_attempts if s else 0, fallbacks=s.fallbacks if s else (),
            log=log)

    def _finish(self, b: int, s: _Slot) -> EpisodeOutcome:
        """The episode's record; the slot is freed."""
        proto = self.settings.protocol
        ep = s.job.episode
        scene = s.scene
        fields = self.pool.cache(s.house).setdefault("goal_fields", {})
        key = (ep.object_category, proto.view_point_radius)
        if key not in fields:
            fields[key] = goal_distance_field(scene, ep.object_category, proto.view_point_radius)
        sim = jax.tree_util.tree_map(lambda a: np.asarray(a[b]), self.sim)
        d = distance_to_goal_host(fields[key], sim.position, scene.grid)
        m = metrics_from_distance(np.float32(d), sim.called_stop, ep.geodesic_distance,
                                  sim.path_length, proto.success_distance)
        record = episode_record(
            ep.episode_id, ep.scene_id, ep.object_category, ep.geodesic_distance, metrics=m,
            stop_reason="stop" if bool(sim.called_stop) else "max_steps",
            num_steps=sim.num_steps, path_length=sim.path_length, collisions=sim.collisions,
            stages=s.stage, judge_attempts=s.judge_attempts, fallbacks=s.fallbacks,
            log=s.log.fields(ep, sim.position, sim.yaw))
        self.slots[b] = None
        self.pool.release(s.house)
        decisions = None if s.decisions is None else s.decisions.arrays(
            s.job.key, ep.object_category, self.corner[b], self.cell)
        return EpisodeOutcome(s.job, record, np.stack(s.positions), s.snapshot, decisions)

    # ------------------------------------------------------------------ frames

    def _corner(self, b: int) -> np.ndarray:
        return self.corner[b]

    def _world_poses(self) -> np.ndarray:
        """f32[B, 3]: every slot's (x, y, yaw), as ``SimState.pose`` but on the host arrays (no
        JAX dispatch)."""
        return np.concatenate([self.sim.position, self.sim.yaw[:, None]], -1).astype(np.float32)

    def _local(self, poses: np.ndarray) -> np.ndarray:
        """Poses f32[B, 3] in each slot's map frame (free slots unchanged)."""
        out = poses.copy()
        for b, s in enumerate(self.slots):
            if s is not None:
                out[b, :2] -= self.corner[b]
        return out

    def _camera(self) -> CameraView | None:
        """The latest frames as the safety check's cameras, in the map frame; the floor mask
        stands in for the segmentation model's (the renderer's floor class)."""
        if not self.settings.semantic_reprojection:
            return None
        B = self.B
        if self.obs is None:
            h, w = self.camera.height, self.camera.width
            eye = np.broadcast_to(np.eye(3, dtype=np.float32), (B, 3, 3))
            return CameraView(eye, eye, np.zeros((B, 3), np.float32), np.ones((B, h, w), bool))
        pose = self.obs.camera_pose  # [B, 4, 4] world from camera
        R = np.transpose(pose[:, :3, :3], (0, 2, 1))  # world to camera
        corner = np.zeros((B, 3), np.float32)
        for b, s in enumerate(self.slots):
            if s is not None:
                corner[b, :2] = self.corner[b]
        # p_cam = R (p_local + corner) - R c = R p_local + R (corner - c)
        t = np.einsum("bij,bj->bi", R, corner - pose[:, :3, 3])
        return CameraView(self.obs.K, R, t.astype(np.float32), self.obs.category == category_id("floor"))

    def _target_gap(self, b: int, s: _Slot, pose: np.ndarray) -> float:
        g = self.perception.gssl
        center = g.center[b, s.target].numpy().astype(np.float64)
        center[:2] -= self._corner(b)
        return target_gap(self._maps(b, "occupied")[0], pose, center, g.size[b, s.target].numpy(),
                          float(g.yaw[b, s.target]), self.cell)
