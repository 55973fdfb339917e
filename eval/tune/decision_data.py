"""A run's decision records as the tuning objective's inputs (``mvpnav_jax.DecisionCells``).

Each decision whose midterm goal came from the value map's argmax (not an approach point or a
kept goal, and with a goal at all) becomes one row: the distance transforms of its maps (the
planner's own ``distance_transform``, computed once), its live cells (known free, ahead of the
agent, at least ``min_goal_distance`` away: where ``Phi_total`` can be positive), its entities
and pose, and each cell's cost (``OBJECTIVES``): by default one minus the progress rate of a
midterm goal there, or the detour through it::

    progress_j = 1 - (D(agent, goal) - D(j, goal)) / D(agent, j)      in [0, 2]
    detour_j = (D(agent, j) + D(j, goal)) / D(agent, goal) - 1 = D(agent, j) / D(agent, goal)
               * progress_j

``D`` geodesic metres on the house's true navigable map and ``goal`` the nearest view point of the
episode's goal category; both are 0 on a shortest path. SPL is the distance gained over the path
walked, so a stage's progress rate is its share of SPL whatever its length; the detour also
weighs a cell by its distance, which favours short hops. ``sight`` is the progress rate to the
cells the goal can be seen from (``eval.world.episodes.sight_cells``) instead: an explore stage,
nearly every decision the value map makes, is done once the goal is in view. This is
privileged information, read here from the simulator's house for offline tuning only; the agent
never sees it. A live cell the truth says is not navigable (a perception error) costs as much as
the decision's worst reachable live cell.

A row keeps its live cells only (nothing else enters the objective), as flat arrays; the rows are
stacked into ``mvpnav_jax.DecisionCells`` by their number of live cells (a group per power of two,
padded to it), each group's entity lists cut to what its rows need (the valid entities first).
"""
from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from eval.agent.decision_records import Decisions, decisions_path
from eval.run.scheduler import record_key
from eval.world.episodes import geodesic_distance, goal_distance_field, sight_cells
from mvpnav_jax import DecisionCells, Entities, distance_transform, frontier_mask

__all__ = ["OBJECTIVES", "Objective", "TuneRow", "prepare_episode", "stack_rows", "stacked_order",
           "run_decisions"]

_ENTITY = ("center", "extent", "score", "explored", "valid")


@dataclasses.dataclass
class TuneRow:
    """One decision's live cells (numpy, f32[L] each; ``xy`` f32[L, 2] in the map frame), its
    entities (``Entities`` fields, the valid first) and exploration gate, and where it comes
    from. ``pose`` f32[3] is the agent's (x, y, yaw) in the map frame; ``chosen_cost`` is the
    cost of the midterm goal the episode chose (the objective's hard cost at the recorded
    parameters is it, when its argmax is the planner's)."""

    key: str
    scene_id: str
    stage: int
    pose: np.ndarray
    xy: np.ndarray
    d_frontier: np.ndarray
    d_obstacle: np.ndarray
    d_unknown: np.ndarray
    dtheta: np.ndarray
    cost: np.ndarray
    entities: dict
    explore: float
    chosen_cost: float

    @property
    def valid_entities(self) -> int:
        return int(self.entities["valid"].sum())


@jax.jit
def _distances(obstacle, unknown, cell):
    """f32[H, W] x 3: metres to the nearest frontier, obstacle and unknown cell (compiled per
    map shape: an episode's decisions share theirs)."""
    return (distance_transform(frontier_mask(obstacle, unknown), cell),
            distance_transform(obstacle, cell), distance_transform(unknown, cell))


# the objective's cells: every STRIDE-th row and column of the map (and the recorded choice). The
# value map is smooth at this scale (Gaussians of at least sigma_min = 0.25 m, distances), and the
# step's cost is its cells times the entities
STRIDE = 2


def _progress(from_agent, to_goal, d0):
    """1 - the progress rate; +inf where the cell or the goal is unreachable."""
    reach = np.isfinite(from_agent) & np.isfinite(to_goal)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = (d0 - to_goal) / from_agent
    return np.where(reach, 1.0 - rate, np.inf)


class Objective(NamedTuple):
    """A decision cell's cost: ``cost(from_agent, to_target, d0)`` f32[H, W] from the true
    geodesic metres agent -> cell, cell -> target and agent -> target, the target being the
    goal's view points (``"view points"``) or the cells it can be seen from (``"sight"``,
    ``eval.world.episodes.sight_cells``)."""

    formula: str
    cost: Callable
    target: str


OBJECTIVES = {
    "progress": Objective(
        "1 - (D(agent, goal) - D(cell, goal)) / D(agent, cell), true geodesic metres to the "
        "goal's view points", _progress, "view points"),
    "sight": Objective(
        "1 - (D(agent, S) - D(cell, S)) / D(agent, cell), true geodesic metres to S, the cells "
        "the goal can be seen from", _progress, "sight"),
    "detour": Objective(
        "(D(agent, cell) + D(cell, goal)) / D(agent, goal) - 1, true geodesic metres to the "
        "goal's view points", lambda from_agent, to_goal, d0: (from_agent + to_goal) / d0 - 1.0,
        "view points"),
}


def prepare_episode(dec: Decisions, scene, scene_id: str, view_point_radius: float,
                    skipped: Counter, stride: int = STRIDE,
                    objective: str = "progress", sight_range: float = 5.0) -> list[TuneRow]:
    """The rows of one episode's decisions (``load_decisions``) in its house ``scene``; the
    decisions left out are counted in ``skipped`` by reason. A row's cells are its live cells on
    every ``stride``-th row and column, and the cell of the recorded g_mid; their costs are
    ``OBJECTIVES[objective]``'s (``sight_range`` metres: how far the goal can be seen)."""
    spec = OBJECTIVES[objective]
    a = dec.arrays
    if not np.allclose(dec.corner, scene.grid.origin, atol=1e-4) or \
            not math.isclose(dec.cell_size, scene.grid.cell_size):
        raise ValueError(f"decisions {dec.key}: the map's corner {dec.corner.tolist()} and cell "
                         f"{dec.cell_size} are not the house {scene_id}'s grid")
    S, H, W = dec.obstacle.shape
    c = dec.cell_size
    h, w = scene.grid.shape
    truth = np.zeros((H, W), bool)
    truth[:h, :w] = scene.navigable
    to_goal = np.full((H, W), np.inf, np.float32)
    to_goal[:h, :w] = (goal_distance_field(scene, dec.object_category, view_point_radius)
                       if spec.target == "view points" else
                       geodesic_distance(scene.navigable, sight_cells(
                           scene, dec.object_category, sight_range), c))
    xs, ys = (np.asarray(v) for v in dec.grid.cell_centers())
    lattice = np.zeros((H, W), bool)
    lattice[::stride, ::stride] = True
    rows = []
    for k in range(S):
        if a["use_goal"][k]:
            skipped["midterm goal given (an approach point or a kept goal)"] += 1
            continue
        if not a["has_goal"][k]:
            skipped["the value map had no goal"] += 1
            continue
        pose = a["pose"][k].astype(np.float32)
        i, j = int(pose[1] / c), int(pose[0] / c)
        d0 = float(to_goal[i, j]) if 0 <= i < H and 0 <= j < W else math.inf
        if not math.isfinite(d0):
            skipped["no true path from the agent to the goal"] += 1
            continue
        if d0 == 0:
            skipped[f"the agent is on the objective's target ({spec.target}) already"] += 1
            continue
        # where the directional layer can be positive (directional_layer's rule), beyond
        # min_goal_distance (plan_stage's)
        dx, dy = xs[None, :] - pose[0], ys[:, None] - pose[1]
        bearing = (np.arctan2(dy, dx) - a["heading"][k] + np.pi) % (2 * np.pi) - np.pi
        own = (np.abs(dx) <= c / 2) & (np.abs(dy) <= c / 2)
        mgd = float(a["param_min_goal_distance"][k])
        near = dx ** 2 + dy ** 2 < mgd ** 2
        live = ~dec.obstacle[k] & ~dec.unknown[k] & (np.abs(bearing) <= np.pi / 2) & ~own & ~near
        if not live.any():
            skipped["no cell could be the midterm goal"] += 1
            continue
        d_f, d_o, d_u = (np.asarray(x) for x in _distances(dec.obstacle[k], dec.unknown[k],
                                                           np.float32(c)))
        start = np.zeros((H, W), bool)
        start[i, j] = True
        from_agent = geodesic_distance(truth, start, c)
        cost = spec.cost(from_agent, to_goal, d0)
        finite = live & np.isfinite(cost)
        if not finite.any():
            skipped["no live cell is truly reachable"] += 1
            continue
        cost = np.where(np.isfinite(cost), cost, cost[finite].max()).astype(np.float32)
        gi, gj = (int(v / c) for v in a["g_mid"][k][::-1])
        chosen = np.zeros((H, W), bool)
        chosen[gi, gj] = True
        r, q = np.nonzero(live & (lattice | chosen))  # row-major: the planner's tie order
        order = np.argsort(~a["entity_valid"][k], kind="stable")  # the valid first
        rows.append(TuneRow(
            dec.key, scene_id, int(a["stage"][k]), pose,
            np.stack([xs[q], ys[r]], -1).astype(np.float32), d_f[r, q], d_o[r, q], d_u[r, q],
            bearing[r, q].astype(np.float32), cost[r, q],
            {n: a[f"entity_{n}"][k][order] for n in _ENTITY}, float(a["explore"][k]),
            float(cost[gi, gj]) if live[gi, gj] else math.nan))
    return rows


def _sizes(row: TuneRow) -> tuple[int, int]:
    """(L, N) of ``row``'s group: its live cells rounded up to a power of two (at least 256),
    and its valid entities to one (at least 4)."""
    cells = max(256, 1 << (len(row.cost) - 1).bit_length())
    return cells, max(4, 1 << max(row.valid_entities - 1, 0).bit_length())


def stack_rows(rows: Sequence[TuneRow]) -> list[DecisionCells]:
    """The rows as ``DecisionCells``, one per power of two of live cells (a group's entity slots
    the most any of its rows needs); within a group, the rows in the order given."""
    by_cells = defaultdict(list)
    for row in rows:
        by_cells[_sizes(row)[0]].append(row)
    groups = []
    for L in sorted(by_cells):
        group = by_cells[L]
        N = max(_sizes(r)[1] for r in group)

        def dense(name, fill=0.0):
            out = np.full((len(group), L) + getattr(group[0], name).shape[1:], fill, np.float32)
            for k, r in enumerate(group):
                out[k, :len(r.cost)] = getattr(r, name)
            return jnp.asarray(out)

        live = np.zeros((len(group), L), bool)
        for k, r in enumerate(group):
            live[k, :len(r.cost)] = True
        groups.append(DecisionCells(
            dense("xy"), dense("d_frontier"), dense("d_obstacle"), dense("d_unknown"),
            dense("dtheta"), dense("cost"), jnp.asarray(live),
            Entities(**{e: jnp.asarray(np.stack([_fit(r.entities[e], N) for r in group]))
                        for e in _ENTITY}),
            jnp.asarray([r.explore for r in group], jnp.float32),
            jnp.ones(len(group), jnp.float32)))
    return groups


def stacked_order(rows: Sequence[TuneRow]) -> list[TuneRow]:
    """The rows in ``stack_rows``' order (group by group)."""
    sizes = [_sizes(r)[0] for r in rows]
    return [r for n in sorted(set(sizes)) for r, m in zip(rows, sizes) if m == n]


def _fit(x: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` slots of an entity field, padded with invalid ones (zeros)."""
    out = np.zeros((n,) + x.shape[1:], x.dtype)
    out[:min(n, len(x))] = x[:n]
    return out


def run_decisions(run_dir: Path) -> tuple[list[tuple[dict, Path]], list[str]]:
    """(record, decisions file) of every finished episode of ``run_dir`` that has one, and the
    keys of those that lack theirs. Only records without error count."""
    run_dir = Path(run_dir)
    found, missing = [], []
    for line in (run_dir / "episodes.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record.get("episode_id") == "-" or record.get("error") is not None:
            continue
        path = decisions_path(run_dir / "decisions", record_key(record))
        (found.append((record, path)) if path.exists() else missing.append(record_key(record)))
    return found, missing
