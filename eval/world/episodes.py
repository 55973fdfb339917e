"""ObjectNav episodes in Habitat's manner: goal view points, geodesic goal fields and a sampler.

A goal category's *view points* are the navigable cell centres within ``radius`` metres (1 m by
default) of any instance of it, the distance being taken to the instance's 2-D box. Distances to
the goal are geodesic: first-order Eikonal travel time (``mvpnav_jax.eikonal_solve``, speed 1) to
the nearest view point over the navigable map, so the success region of the metrics is the view
point set, as in Habitat's ObjectNav (``DistanceToGoal`` measured to view points).

Connectivity is 4-neighbour throughout: the Godunov update reads axis neighbours only, so a cell
touching the rest through a corner alone is unreachable in the field and is no part of a component.

Legend: ``H, W`` map rows and columns; ``V`` view points; ``G`` goal instances.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Callable, Sequence

import jax
import numpy as np
from scipy import ndimage

from eval.world.scenes import Scene
from eval.world.scenes.vocabulary import CATEGORIES, HM3D_GOALS, category_id
from mvpnav_jax import eikonal_solve

__all__ = [
    "Episode",
    "GoalSet",
    "EpisodeSamplingError",
    "goal_set",
    "view_points",
    "sight_cells",
    "geodesic_distance",
    "goal_distance_field",
    "largest_component",
    "habitat_keep_rate",
    "scene_rng",
    "sample_episodes",
]

_solve = jax.jit(eikonal_solve, static_argnames=("max_iters",))
_SHAPE_STEP = 64
_MAX_ITERS = 256  # iterations are four sweeps each; houses converge in far fewer


@dataclasses.dataclass(frozen=True)
class Episode:
    """One ObjectNav episode, in the project frame (x, y on the floor, yaw CCW from +x).

    Attributes:
      episode_id: unique within the scene's episodes.
      scene_id: the scene's name.
      start_position: (x, y) metres, a navigable cell centre.
      start_yaw: radians, counter-clockwise from +x, in [-pi, pi).
      object_category: the goal category.
      geodesic_distance: metres from the start to the nearest view point (the goal field there).
      euclidean_distance: straight-line metres from the start to the nearest view point.
      closest_goal_id: instance id (1 + object index) of the goal the geodesic leads to.
    """

    episode_id: str
    scene_id: str
    start_position: tuple[float, float]
    start_yaw: float
    object_category: str
    geodesic_distance: float
    euclidean_distance: float
    closest_goal_id: int


@dataclasses.dataclass(frozen=True, eq=False)
class GoalSet:
    """The goals of one category in one scene.

    Attributes:
      scene_id: the scene's name.
      category: the goal category.
      instance_ids: ``G`` instance ids (1 + object index), ascending.
      centers: f32[G, 3], each instance's box centre (x, y, z).
      view_points: f32[V, 2], (x, y) of the view point cells, grouped by ``view_instance`` in the
        order of ``instance_ids``, each group in raster order.
      view_instance: i32[V], the instance each view point belongs to: the nearest one (by box
        distance, ties to the lower id), so every view point is listed once.
    """

    scene_id: str
    category: str
    instance_ids: tuple[int, ...]
    centers: np.ndarray
    view_points: np.ndarray
    view_instance: np.ndarray


class EpisodeSamplingError(ValueError):
    """No (or too few) episodes could be sampled in a scene; ``scene_id`` and ``reason`` say why."""

    def __init__(self, scene_id: str, reason: str):
        super().__init__(f"scene {scene_id!r}: {reason}")
        self.scene_id = scene_id
        self.reason = reason


# ---------------------------------------------------------------------------------- goals


def _box_distance(obj, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """f64[H, W]: distance from each cell centre to the object's 2-D box (0 inside).

    Exact for any box size, so an object smaller than a cell (which covers no cell centre) still
    has view points.
    """
    c, s = np.cos(obj.yaw), np.sin(obj.yaw)
    dx = xs[None, :] - obj.center[0]
    dy = ys[:, None] - obj.center[1]
    u = np.abs(c * dx + s * dy) - 0.5 * obj.size[0]
    v = np.abs(-s * dx + c * dy) - 0.5 * obj.size[1]
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))


def goal_set(scene: Scene, category: str, radius: float = 1.0) -> GoalSet:
    """The instances of ``category`` and their view points: navigable cell centres within ``radius``
    metres of an instance's 2-D box. ``V = 0`` when the category is absent or no navigable cell is
    near enough.

    Raises:
      KeyError: ``category`` is not in the vocabulary.
      ValueError: ``radius`` is negative.
    """
    category_id(category)
    if not radius >= 0:
        raise ValueError(f"view point radius must be >= 0, got {radius}")
    ids = scene.instances_of(category)
    xs, ys = (np.asarray(a, np.float64) for a in scene.grid.cell_centers())
    dist = (np.stack([_box_distance(scene.objects[k - 1], xs, ys) for k in ids]) if ids
            else np.full((1, *scene.grid.shape), np.inf))
    rows, cols = np.nonzero(scene.navigable & (np.min(dist, axis=0) <= radius))
    owner = np.asarray(ids, np.int32)[np.argmin(dist, axis=0)[rows, cols]]
    order = np.argsort(owner, kind="stable")  # np.nonzero is raster order; keep it per instance
    rows, cols, owner = rows[order], cols[order], owner[order]
    centers = np.array([scene.objects[k - 1].center for k in ids], np.float32).reshape(-1, 3)
    return GoalSet(
        scene_id=scene.name,
        category=category,
        instance_ids=tuple(ids),
        centers=centers,
        view_points=np.stack([xs[cols], ys[rows]], axis=-1).astype(np.float32).reshape(-1, 2),
        view_instance=owner,
    )


def view_points(scene: Scene, category: str, radius: float = 1.0) -> np.ndarray:
    """f32[V, 2]: the (x, y) view points of ``category`` (see :func:`goal_set`)."""
    return goal_set(scene, category, radius).view_points


def sight_cells(scene: Scene, category: str, sight_range: float) -> np.ndarray:
    """bool[H, W]: the navigable cells from which an instance of ``category`` can be seen: within
    ``sight_range`` metres of its 2-D box, the straight segment from the cell centre to the box's
    nearest point crossing no opaque cell (a wall, or outside every floor and door). A plan-view
    approximation of what a camera at any heading would see; all False when the category is
    absent.

    Raises:
      KeyError: ``category`` is not in the vocabulary.
    """
    category_id(category)
    grid = scene.grid
    opaque = scene.wall | ~(scene.floor | scene.door)
    xs, ys = (np.asarray(a, np.float64) for a in grid.cell_centers())
    seen = np.zeros(grid.shape, bool)
    for k in scene.instances_of(category):
        obj = scene.objects[k - 1]
        rows, cols = np.nonzero(scene.navigable & (_box_distance(obj, xs, ys) <= sight_range))
        if not len(rows):
            continue
        px, py = xs[cols], ys[rows]
        # the box's nearest point: the cell's offset in the box frame, clamped to the box
        c, s = np.cos(obj.yaw), np.sin(obj.yaw)
        dx, dy = px - obj.center[0], py - obj.center[1]
        u = np.clip(c * dx + s * dy, -0.5 * obj.size[0], 0.5 * obj.size[0])
        v = np.clip(-s * dx + c * dy, -0.5 * obj.size[1], 0.5 * obj.size[1])
        qx, qy = obj.center[0] + c * u - s * v, obj.center[1] + s * u + c * v
        for a in range(0, len(rows), _SIGHT_CHUNK):  # bounded memory: cells x samples
            b = slice(a, a + _SIGHT_CHUNK)
            clear = ~opaque[_segment_cells(grid, px[b], py[b], qx[b], qy[b],
                                           sight_range)].any(axis=1)
            seen[rows[b][clear], cols[b][clear]] = True
    return seen


_SIGHT_CHUNK = 4096


def _segment_cells(grid, px, py, qx, qy, length: float) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) i64[P, S]: the cells of points every half cell along the segments p -> q f64[P]
    (none longer than ``length`` metres), clamped to the grid."""
    t = np.linspace(0.0, 1.0, int(np.ceil(2 * (length + 1e-6) / grid.cell_size)) + 1)
    sx = px[:, None] + t[None, :] * (qx - px)[:, None]
    sy = py[:, None] + t[None, :] * (qy - py)[:, None]
    i, j = _world_to_cell(grid, sx, sy)
    return np.clip(i, 0, grid.shape[0] - 1), np.clip(j, 0, grid.shape[1] - 1)


def _world_to_cell(grid, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) int arrays of the cells containing world points ``x``, ``y``: GridSpec's
    world_to_cell rule in numpy (JAX would compile for every number of points)."""
    return (np.floor((y - grid.origin[1]) / grid.cell_size).astype(int),
            np.floor((x - grid.origin[0]) / grid.cell_size).astype(int))


def _point_mask(grid, points: np.ndarray) -> np.ndarray:
    """bool[H, W]: the cells containing ``points`` f32[V, 2] (all inside the grid)."""
    mask = np.zeros(grid.shape, bool)
    points = np.asarray(points, np.float64).reshape(-1, 2)
    mask[_world_to_cell(grid, points[:, 0], points[:, 1])] = True
    return mask


# ---------------------------------------------------------------------------------- geodesics


def geodesic_distance(traversable: np.ndarray, sources: np.ndarray, cell_size: float) -> np.ndarray:
    """f32[H, W]: geodesic metres from ``sources`` bool[H, W] over ``traversable`` bool[H, W]
    (first-order Eikonal, speed 1 on traversable cells, 0 elsewhere); +inf where unreachable and
    everywhere when there is no source.

    Solved on the CPU whatever the default backend, so episodes sampled on a GPU machine match
    those sampled anywhere else.

    Raises:
      RuntimeError: the solver did not converge (it would return an over-estimate).
    """
    traversable, sources = np.asarray(traversable, bool), np.asarray(sources, bool)
    H, W = traversable.shape
    # padded with blocked cells to a multiple of _SHAPE_STEP: houses of many sizes share a few
    # compiled solvers, and blocked cells change no distance
    pad = ((0, -H % _SHAPE_STEP), (0, -W % _SHAPE_STEP))
    with jax.default_device(jax.devices("cpu")[0]):
        res = _solve(np.pad(traversable, pad), np.pad(sources, pad), np.float32(cell_size),
                     max_iters=_MAX_ITERS)
    if not float(res.residual) <= 1e-5:
        raise RuntimeError(f"eikonal: no convergence in {int(res.iterations)} iterations "
                           f"(residual {float(res.residual):.3g})")
    return np.asarray(res.distance)[:H, :W]


def goal_distance_field(scene: Scene, category: str, radius: float = 1.0) -> np.ndarray:
    """f32[H, W]: geodesic metres from each cell to the nearest view point of ``category`` over
    ``scene.navigable``: 0 on view points, +inf on non-navigable cells, cells cut off from every
    view point, and everywhere when the category has no view point."""
    goals = goal_set(scene, category, radius)
    return geodesic_distance(scene.navigable, _point_mask(scene.grid, goals.view_points),
                             scene.grid.cell_size)


def largest_component(navigable: np.ndarray) -> np.ndarray:
    """bool[H, W]: the largest 4-connected component of ``navigable`` bool[H, W] (ties to the one
    met first in raster order); all False when nothing is navigable."""
    labels, count = ndimage.label(navigable)
    if count == 0:
        return np.zeros(navigable.shape, bool)
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))


def _centre(grid, i: int, j: int) -> np.ndarray:
    """f64[2]: the (x, y) centre of cell (i, j)."""
    return np.array([grid.origin[0] + (j + 0.5) * grid.cell_size,
                     grid.origin[1] + (i + 0.5) * grid.cell_size])


def _descend(field: np.ndarray, cell: tuple[int, int]) -> tuple[int, int]:
    """The view point (a cell where ``field`` is 0) reached from ``cell`` by steepest descent over
    4-neighbours. Every finite non-source cell of a Godunov field has a strictly lower axis
    neighbour, so the walk ends on a source."""
    H, W = field.shape
    i, j = cell
    while field[i, j] > 0:
        nbrs = [(a, b) for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))
                if 0 <= a < H and 0 <= b < W]
        a, b = min(nbrs, key=lambda rc: field[rc])
        if not field[a, b] < field[i, j]:
            raise RuntimeError(f"goal field has a local minimum off the view points at {(i, j)}")
        i, j = a, b
    return i, j


# ---------------------------------------------------------------------------------- sampling


def habitat_keep_rate(ratio: float) -> float:
    """Probability of keeping an episode whose geodesic/euclidean ratio is below the threshold:
    habitat-lab's ``_ratio_sample_rate``, ``20 (ratio - 0.98)^2`` (0.008 at 1.0, 0.098 at 1.05),
    clipped to [0, 1]."""
    return float(min(1.0, 20.0 * (ratio - 0.98) ** 2))


def scene_rng(scene: Scene, seed: int) -> np.random.Generator:
    """A generator seeded from ``seed`` and a SHA-256 digest of the scene's vector description and
    name (``Scene.to_dict``), so the same (scene, seed) draws the same numbers in any process."""
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    blob = json.dumps(scene.to_dict(), sort_keys=True).encode()
    digest = int.from_bytes(hashlib.sha256(blob).digest()[:16], "little")
    return np.random.default_rng([int(seed), digest])


@dataclasses.dataclass
class _Candidate:
    """A goal category that episodes can be drawn for."""

    goals: GoalSet
    field: np.ndarray  # f32[H, W]
    starts: np.ndarray  # i64[S, 2] admissible start cells, raster order


def _candidates(scene, categories, lo, hi, radius) -> tuple[list[_Candidate], list[str]]:
    """The categories with at least one admissible start, and why each other one has none."""
    component = largest_component(scene.navigable)
    present = set(scene.categories_present())
    out, why = [], []
    for cat in categories:
        if cat not in present:
            why.append(f"{cat}: absent")
            continue
        goals = goal_set(scene, cat, radius)
        if len(goals.view_points) == 0:
            why.append(f"{cat}: no navigable cell within {radius} m of it")
            continue
        field = geodesic_distance(scene.navigable, _point_mask(scene.grid, goals.view_points),
                                  scene.grid.cell_size)
        reach = component & np.isfinite(field)
        d = field.astype(np.float64)
        ok = reach & (d >= lo) & (d <= hi)
        if ok.any():
            out.append(_Candidate(goals, field, np.argwhere(ok)))
        elif not reach.any():
            why.append(f"{cat}: its view points are cut off from the largest navigable component")
        else:
            why.append(f"{cat}: no start in the largest component at a geodesic distance in "
                       f"[{lo}, {hi}] m")
    return out, why


def sample_episodes(
    scene: Scene,
    n: int,
    seed: int,
    *,
    categories: Sequence[str] = HM3D_GOALS,
    min_geodesic: float = 1.0,
    max_geodesic: float = 30.0,
    view_point_radius: float = 1.0,
    easy_ratio: float | None = 1.05,
    easy_keep: Callable[[float], float] = habitat_keep_rate,
    max_tries: int | None = None,
) -> list[Episode]:
    """Sample ``n`` ObjectNav episodes in ``scene``, deterministically from (scene, seed).

    Each episode draws a goal category uniformly from the ``categories`` that can host one (taken
    in vocabulary order, whatever the order given), then a start cell uniformly from the cells of
    the largest navigable component whose geodesic distance to that category's view points lies in
    ``[min_geodesic, max_geodesic]`` (so the goal is reachable), and a yaw uniformly in [-pi, pi).
    The start is the cell's centre, so ``geodesic_distance`` is the goal field there.

    Too-easy episodes are thinned as in habitat-lab's episode generators: when the ratio of the
    geodesic to the euclidean distance (both to the nearest view point, so the ratio is >= 1 up to
    discretisation and 1 means a straight line) is below ``easy_ratio``, the start is kept with
    probability ``easy_keep(ratio)`` (habitat-lab's rate by default); otherwise the episode is
    drawn again, category and start.
    habitat-lab's ObjectNav generator takes the euclidean distance to the goal object's centre
    instead, which puts many ratios below 1; ``easy_ratio=None`` turns the thinning off.

    Args:
      scene: the house.
      n: number of episodes (>= 0).
      seed: non-negative integer; with the scene it seeds the generator (:func:`scene_rng`).
      categories: candidate goal categories; those absent from the scene are skipped.
      min_geodesic, max_geodesic: metres, the admissible start distances.
      view_point_radius: metres, see :func:`goal_set`.
      easy_ratio, easy_keep: the thinning of straight episodes described above.
      max_tries: start draws allowed in all (default ``100 * n + 100``).

    Returns:
      ``n`` episodes, ids ``"0"`` to ``str(n - 1)``.

    Raises:
      EpisodeSamplingError: no category can host an episode (the reason lists each category's
        obstacle), or the draws ran out before ``n`` episodes were kept; nothing is returned then.
      ValueError: bad arguments.
    """
    if n < 0 or not 0 <= min_geodesic <= max_geodesic:
        raise ValueError(f"need n >= 0 and 0 <= min_geodesic <= max_geodesic, got n={n}, "
                         f"[{min_geodesic}, {max_geodesic}]")
    for cat in categories:
        category_id(cat)
    rng = scene_rng(scene, seed)
    if n == 0:
        return []
    ordered = [c for c in CATEGORIES if c in set(categories)]
    cands, why = _candidates(scene, ordered, min_geodesic, max_geodesic, view_point_radius)
    if not cands:
        raise EpisodeSamplingError(scene.name, "no ObjectNav episode can be sampled: "
                                   + "; ".join(why))
    max_tries = 100 * n + 100 if max_tries is None else max_tries
    episodes: list[Episode] = []
    tries = thinned = 0
    while len(episodes) < n:
        if tries >= max_tries:
            raise EpisodeSamplingError(
                scene.name, f"kept {len(episodes)} of {n} episodes in {max_tries} draws "
                f"({thinned} thinned as geodesic/euclidean < {easy_ratio})")
        tries += 1
        cand = cands[int(rng.integers(len(cands)))]
        i, j = (int(v) for v in cand.starts[int(rng.integers(len(cand.starts)))])
        start = _centre(scene.grid, i, j)
        geo = float(cand.field[i, j])
        euc = float(np.min(np.hypot(*(cand.goals.view_points.astype(np.float64) - start).T)))
        ratio = geo / euc if euc > 0 else 1.0
        if easy_ratio is not None and ratio < easy_ratio and rng.random() >= easy_keep(ratio):
            thinned += 1
            continue
        vi, vj = _descend(cand.field, (i, j))
        k = int(np.argmin(np.hypot(*(cand.goals.view_points - _centre(scene.grid, vi, vj)).T)))
        episodes.append(Episode(
            episode_id=str(len(episodes)),
            scene_id=scene.name,
            start_position=(float(start[0]), float(start[1])),
            start_yaw=float(rng.uniform(-np.pi, np.pi)),
            object_category=cand.goals.category,
            geodesic_distance=geo,
            euclidean_distance=euc,
            closest_goal_id=int(cand.goals.view_instance[k]),
        ))
    return episodes
