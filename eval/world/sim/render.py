"""A first-person renderer of the 2.5D scene in JAX: depth, semantics and RGB, exact ray casting.

The scene is what ``SceneArrays`` holds: the floor plane z = 0 on floor cells, wall cells solid
from 0 to the scene's wall height, door cells solid from ``door_top`` to the wall height (the
lintel), and up to L object bands ``[band_lo, band_hi]`` per cell. There is no ceiling: rays that
pass over the walls see nothing.

How a frame is cast: each pixel ray's horizontal projection is walked through the grid cells with
a 2-D DDA, at most enough steps to cover ``max_depth``, and the ray's height interval over each
cell is met with the cell's solids: on a solid's side face where the ray enters the cell at a
height inside it, on its top or bottom face where the ray crosses ``hi`` or ``lo`` inside the
cell. The floor plane is met analytically where a descending ray reaches z = 0 on a floor cell.
The nearest hit wins. Two ways of walking, by the pitch (a static choice):

- ``pitch_deg == 0``: all pixels of an image column share their horizontal direction, so one
  walk per column serves its h rays. The walk collects the first ``_RUNS`` runs of consecutive
  cells holding one solid (a wall, a lintel of one height, one object in one band layer); each
  run is a rectangle in (metres over the floor, height) that every ray of the column meets
  exactly as above. A solid past the ``_RUNS``-th run of its walk is not seen (walks through
  several cluttered rooms; 16 runs were enough in every test view). The walks stop once every
  one has left the grid or entered a wall as high as the scene's tallest object: nothing behind
  such a wall can be seen, and the walls of the room around the agent end most walks.
- other pitches: each pixel walks alone, ``_ROWS_PER_MARCH`` image rows at a time, testing each
  cell's solids as it enters it, until every ray of those rows has met something nearer than its
  walk has come or left the grid. Much more walking: ~20x slower than pitch 0.

Conventions:
  pose: f32[3] (x, y, yaw), yaw counter-clockwise from +x; the camera looks along the yaw from
    ``camera_height`` above the agent's (x, y).
  camera axes: OpenCV, x right, y down, z forward (the optical axis). ``camera_pose`` is
    world-from-camera, so a pixel (u, v) (column, row; pixel centres at integer coordinates) with
    depth d lands at ``camera_pose @ [d * K^-1 (u, v, 1), 1]``.
  pitch_deg: positive looks down (AI2-THOR's camera horizon), the optical axis below the horizon.
  depth: z-depth along the optical axis, as Habitat's depth sensor; 0 where nothing lies within
    ``max_depth`` (as Habitat reports missing geometry), with category and instance 0 and RGB black.
  category: vocabulary ids: floor, wall, door (a lintel), an object's category; 0 void.
  instance: the object's instance id, 0 for structure and void.

Legend: ``B`` batch, ``h, w`` image rows and columns, ``H, W`` grid, ``L`` band layers, ``G`` ray
groups (walks), ``R`` rays per group, ``N`` walk steps, ``C`` candidate runs per walk.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from eval.world.scenes.vocabulary import DOOR, FLOOR, WALL, palette

from .scene_arrays import SceneArrays

__all__ = ["CameraConfig", "Observation", "camera_pose", "render", "render_batch"]

_RUNS = 24  # runs of one solid (wall, lintel, object band) kept per walk; 16 sufficed in tests
_CHUNK = 32  # cells walked between checks that every walk of a column group is done
_ROWS_PER_MARCH = 8  # image rows marched together at a pitch: they stop when all are done
_LIGHT = np.array([0.4, 0.25, 0.88]) / np.linalg.norm([0.4, 0.25, 0.88])  # towards the light
_AMBIENT = 0.45
_FOG = 0.35  # brightness lost at max_depth
_X_FACE, _Y_FACE, _Z_FACE = 0, 1, 2  # hit face normal along world x, y or z


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The depth/semantic/RGB camera (static: hashable, passed to ``jit`` as such).

    Attributes:
      width, height: image size in pixels (Habitat ObjectNav renders 640x480; 160x120 here).
      hfov_deg: horizontal field of view (HM3D ObjectNav: 79).
      camera_height: metres above the floor (habitat-lab ObjectNav: 0.88).
      pitch_deg: tilt of the optical axis, positive looking down.
      max_depth: metres; nothing farther is seen (Habitat's default depth range: 10).
    """

    width: int = 160
    height: int = 120
    hfov_deg: float = 79.0
    camera_height: float = 0.88
    pitch_deg: float = 0.0
    max_depth: float = 10.0

    def __post_init__(self):
        if self.width < 1 or self.height < 1 or not 0 < self.hfov_deg < 180 or not self.max_depth > 0:
            raise ValueError(f"CameraConfig needs a positive size and depth and 0 < hfov < 180: {self}")
        if not -90 < self.pitch_deg < 90:
            raise ValueError(f"CameraConfig.pitch_deg must lie in (-90, 90): {self.pitch_deg}")

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels): the image's full width spans ``hfov_deg``."""
        return 0.5 * self.width / math.tan(math.radians(0.5 * self.hfov_deg))

    def intrinsics(self) -> np.ndarray:
        """K f32[3, 3]: pinhole, principal point at the image centre ((w - 1) / 2, (h - 1) / 2)
        with pixel centres at integer coordinates."""
        f = self.focal
        return np.array([[f, 0.0, 0.5 * (self.width - 1)], [0.0, f, 0.5 * (self.height - 1)],
                         [0.0, 0.0, 1.0]], np.float32)


class Observation(NamedTuple):
    """One frame (add a leading ``B`` for a batch).

    Attributes:
      depth: f32[h, w], metres of z-depth, 0 for no hit within max_depth.
      category: i32[h, w], vocabulary ids (0 void).
      instance: i32[h, w], object instance ids (0 structure or void).
      rgb: u8[h, w, 3], the category palette shaded by the hit face and the distance.
      K: f32[3, 3], the intrinsics.
      camera_pose: f32[4, 4], world-from-camera (OpenCV camera axes).
    """

    depth: jax.Array
    category: jax.Array
    instance: jax.Array
    rgb: jax.Array
    K: jax.Array
    camera_pose: jax.Array


def _rotation(yaw, pitch: float) -> jax.Array:
    """f32[3, 3] world-from-camera rotation: columns are the camera's x (right), y (down) and z
    (forward) axes in the world."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    zero = jnp.zeros_like(c)
    right = jnp.stack([s, -c, zero])
    forward = jnp.stack([cp * c, cp * s, zero - sp])
    down = jnp.stack([-sp * c, -sp * s, zero - cp])
    return jnp.stack([right, down, forward], axis=1)


def camera_pose(pose: jax.Array, camera: CameraConfig) -> jax.Array:
    """f32[4, 4]: the world-from-camera transform of an agent at ``pose`` f32[3] (x, y, yaw)."""
    pose = jnp.asarray(pose, jnp.float32)
    rot = _rotation(pose[2], math.radians(camera.pitch_deg))
    t = jnp.stack([pose[0], pose[1], jnp.float32(camera.camera_height)])
    top = jnp.concatenate([rot, t[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], jnp.float32)], axis=0)


# ------------------------------------------------------------------------------ ray tables


def _ray_table(camera: CameraConfig):
    """Per-pixel ray geometry in the agent's frame, static numpy.

    A ray at z-depth t has moved ``t * speed`` metres over the floor, in the direction ``turn``
    radians counter-clockwise from the yaw, and climbed ``slope`` metres per metre over the floor.

    Returns:
      (turn, speed, slope): f64[h, w] each.
    """
    K = camera.intrinsics().astype(np.float64)
    xn = (np.arange(camera.width) - K[0, 2]) / K[0, 0]
    yn = (np.arange(camera.height) - K[1, 2]) / K[1, 1]
    xn, yn = np.meshgrid(xn, yn)
    cp, sp = math.cos(math.radians(camera.pitch_deg)), math.sin(math.radians(camera.pitch_deg))
    ahead = cp - yn * sp  # horizontal component along the yaw
    rise = -(yn * cp + sp)
    speed = np.maximum(np.hypot(xn, ahead), 1e-9)
    return np.arctan2(-xn, ahead), speed, rise / speed


def _walk_steps(camera: CameraConfig, cell_size: float, speed_max: float) -> int:
    """N: walk steps that cover every cell within ``max_depth`` of z-depth along any ray."""
    reach = camera.max_depth * speed_max / cell_size
    return int(math.ceil(reach * math.sqrt(2.0))) + 2


# ------------------------------------------------------------------------------ walking the grid


class _Dda(NamedTuple):
    """A 2-D DDA through the grid for G walks; each field [2, G], x then y."""

    cell0: jax.Array  # i32, the start cell (column, row)
    step: jax.Array  # i32, +1 or -1
    first: jax.Array  # metres to the first grid line crossed
    gap: jax.Array  # metres between grid lines crossed
    flat: jax.Array  # bool, the walk never crosses these lines


def _dda(origin_xy, angle, cell_size: float) -> _Dda:
    """Walks from ``origin_xy`` f32[2] (grid cells from the grid corner) along ``angle`` f32[G]."""
    d = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    cell0 = jnp.floor(origin_xy)[:, None]
    flat = jnp.abs(d) < 1e-12
    gap = cell_size / jnp.where(flat, 1.0, jnp.abs(d))
    first = jnp.where(d >= 0, cell0 + 1 - origin_xy[:, None], origin_xy[:, None] - cell0) * gap
    return _Dda(cell0.astype(jnp.int32), jnp.where(d >= 0, 1, -1).astype(jnp.int32), first, gap, flat)


def _dda_step(dda: _Dda, count):
    """The cell after ``count`` i32[2, G] crossings of x and y grid lines, and the next crossing.

    Returns:
      (i, j, s_out, cross_x, count): the cell's row and column, the metres where the walk leaves
      it, whether through an x grid line, and the crossings after leaving it.
    """
    cell = dda.cell0 + dda.step * count
    nxt = jnp.where(dda.flat, jnp.inf, dda.first + count * dda.gap)
    cross_x = nxt[0] <= nxt[1]
    return cell[1], cell[0], jnp.minimum(nxt[0], nxt[1]), cross_x, \
        count + jnp.stack([cross_x, ~cross_x]).astype(jnp.int32)


def _cell(arrays: SceneArrays, scene, i, j) -> jax.Array:
    """f32[1 + L, ...]: what cells (i, j) i32[...] hold: the structure code (-1 wall, a door's
    ``door_top``, 0 nothing), then each band's instance id; 0 outside the grid. Structure comes
    first: where a wall and an object share a cell the wall wins a tie (it agrees better with
    the meshes than the object winning)."""
    H, W = arrays.shape
    L = arrays.band_instance.shape[1]
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    i, j = jnp.clip(i, 0, H - 1), jnp.clip(j, 0, W - 1)
    code = jnp.where(arrays.wall[scene, i, j], -1.0, arrays.door_top[scene, i, j])
    layer = jnp.arange(L).reshape((L,) + (1,) * i.ndim)
    band = arrays.band_instance[scene, layer, i, j].astype(jnp.float32)
    return jnp.where(inside, jnp.concatenate([code[None], band]), 0.0)


def _extent(arrays: SceneArrays, scene, key, slot, i, j):
    """(lo, hi): the height range of the solid ``key`` in ``slot`` (0 structure, 1 + l band l) of
    cells (i, j); all broadcastable arrays."""
    H, W = arrays.shape
    layer, i, j = jnp.maximum(slot - 1, 0), jnp.clip(i, 0, H - 1), jnp.clip(j, 0, W - 1)
    band = slot > 0
    lo = jnp.where(band, arrays.band_lo[scene, layer, i, j], jnp.maximum(key, 0.0))
    hi = jnp.where(band, arrays.band_hi[scene, layer, i, j], arrays.wall_height[scene])
    return lo, hi


def _labels(arrays: SceneArrays, scene, key, slot):
    """(category, instance) i32 of the solid ``key`` in ``slot``."""
    band = slot > 0
    instance = jnp.where(band, key, 0).astype(jnp.int32)
    structure = jnp.where(key < 0, WALL, DOOR)
    return jnp.where(band, arrays.instance_category[scene, instance], structure), instance


def _enter(s0, s1, lo, hi, inv_slope):
    """Where rays rising ``1 / inv_slope`` metres per metre from height 0 first meet the rectangle
    [s0, s1] x [lo, hi] (metres over the floor, height relative to the camera); broadcastable.

    Returns:
      (enter, hit, side): the distance, whether it is met, and whether on its side at s0 (else on
      its top or bottom).
    """
    at_lo, at_hi = lo * inv_slope, hi * inv_slope
    z_in = jnp.minimum(at_lo, at_hi)
    enter = jnp.maximum(s0, z_in)
    return enter, enter <= jnp.minimum(s1, jnp.maximum(at_lo, at_hi)), z_in <= s0


def _inverse_slope(slope):
    """1 / slope; a horizontal ray stays inside or outside a band, which a tiny slope gives with
    finite numbers."""
    return 1.0 / jnp.where(jnp.abs(slope) < 1e-9, 1e-9, slope)


# ------------------------------------------------------------------------------ one walk per column


class _Runs(NamedTuple):
    """The first C runs of cells holding one solid along each walk (each [G, C]): rectangles in
    (metres over the floor, height) its rays may meet. Missing runs have s0 = inf."""

    s0: jax.Array  # where the walk enters the run's first cell
    s1: jax.Array  # ... and leaves its last (inf: past the walk's end)
    lo: jax.Array
    hi: jax.Array
    face: jax.Array  # _X_FACE or _Y_FACE: the grid line crossed into the first cell
    category: jax.Array
    instance: jax.Array


def _first_reaching(cum, target, pick) -> jax.Array:
    """i32[...]: the first step k with ``pick(cum, k) >= target`` [...], ``cum`` non-decreasing
    over its leading N steps (N where none): a binary search."""
    n = cum.shape[0]
    lo, hi = jnp.zeros_like(target), jnp.full_like(target, n)
    for _ in range(n.bit_length()):
        mid = (lo + hi) // 2
        right = pick(cum, jnp.minimum(mid, n - 1)) < target
        lo, hi = jnp.where(right, mid + 1, lo), jnp.where(right, hi, mid)
    return lo


def _walk_until_hidden(walk_chunk, carry, n_steps: int, G: int, slots: int):
    """``_collect``'s walk, ``_CHUNK`` steps at a time until every walk is hidden (the carry's
    last field) or ``n_steps`` are covered; the steps not walked hold the counts of the last
    step walked (they start and end no run). Returns its [N, ...] step outputs, N the steps
    rounded up to whole chunks."""
    chunks = -(-n_steps // _CHUNK)
    N = chunks * _CHUNK
    steps = (jnp.zeros((N, G), jnp.int32), jnp.zeros((N, G), jnp.int32), jnp.zeros((N, G)),
             jnp.zeros((N, G), jnp.int32), jnp.zeros((N, slots, G), jnp.int32),
             jnp.zeros((N, slots, G), jnp.int32))
    done, _, (i, j, s_in, face, started, ended) = jax.lax.while_loop(
        lambda state: (state[0] < chunks) & ~jnp.all(state[1][-1]), walk_chunk, (0, carry, steps))
    walked = (jnp.arange(N) < done * _CHUNK)[:, None, None]
    last = done * _CHUNK - 1
    started = jnp.where(walked, started, started[last])
    ended = jnp.where(walked, ended, ended[last])
    return i, j, s_in, face, started, ended


def _collect(arrays: SceneArrays, scene, origin_xy, angle, height: float, n_steps: int,
             early_stop: bool = True) -> _Runs:
    """Walk up to ``n_steps`` cells from ``origin_xy`` f32[2] (grid cells from the grid corner)
    along ``angle`` f32[G] and collect the first ``_RUNS`` runs of cells holding the same solid: a
    wall, a lintel of one height, or one object in one band layer.

    The walks go ``_CHUNK`` cells at a time and stop once every walk has left the grid or entered
    a wall cell that hides all behind it: a wall as high as the tallest object, above the camera at
    ``height``. A ray meets such a wall's side or passes over its top while climbing, above every
    solid, so the cells behind it change no pixel, and the frames equal a full walk's. Under
    ``vmap`` the loop would run to the batch's slowest walk and its writes would become scatters
    (twice slower than the full walk): ``early_stop=False`` walks all ``n_steps`` at once."""
    G = angle.shape[0]
    slots = 1 + arrays.band_instance.shape[1]
    dda = _dda(origin_xy, angle, arrays.cell_size)
    wall_height = arrays.wall_height[scene]
    opaque = (wall_height >= arrays.solid_top[scene]) & (wall_height > height)
    H, W = arrays.shape

    def advance(carry, _):
        count, s_in, face, prev, started, ended, hidden = carry
        i, j, s_out, cross_x, count = _dda_step(dda, count)
        key = _cell(arrays, scene, i, j)
        changed = key != prev
        started = started + ((key != 0) & changed)
        ended = ended + ((prev != 0) & changed)  # a run ended on the step before
        outside = (i < 0) | (i >= H) | (j < 0) | (j >= W)  # a walk never comes back to the grid
        hidden = hidden | outside | (opaque & (key[0] < 0))
        carry = (count, s_out, jnp.where(cross_x, _X_FACE, _Y_FACE), key, started, ended, hidden)
        return carry, (i, j, s_in, face, started, ended)

    def walk_chunk(state):
        c, carry, steps = state
        carry, chunk = jax.lax.scan(advance, carry, None, length=_CHUNK)
        steps = tuple(jax.lax.dynamic_update_slice_in_dim(a, b, c * _CHUNK, axis=0)
                      for a, b in zip(steps, chunk))
        return c + 1, carry, steps

    zero = jnp.zeros((slots, G), jnp.int32)
    carry = (jnp.zeros((2, G), jnp.int32), jnp.zeros(G), jnp.full(G, _X_FACE), jnp.zeros((slots, G)),
             zero, zero, jnp.zeros(G, bool))
    if early_stop:
        i, j, s_in, face, started, ended = _walk_until_hidden(walk_chunk, carry, n_steps, G, slots)
        n_steps = started.shape[0]  # the steps' length from here on
    else:
        _, (i, j, s_in, face, started, ended) = jax.lax.scan(advance, carry, None, length=n_steps)

    # run r starts at the first step where r + 1 runs have started, in that step's slot that
    # brings the count past r; it ends where its slot has ended as many runs
    g = jnp.arange(G)[:, None]
    total = started.sum(1)  # [N, G]
    r = jnp.arange(_RUNS)[None]
    k = _first_reaching(total, r + 1, lambda c, m: c[m, g])
    found = k < n_steps
    k = jnp.minimum(k, n_steps - 1)
    prev = jnp.maximum(k - 1, 0)
    new = started[k, :, g] - jnp.where((k > 0)[..., None], started[prev, :, g], 0)  # [G, C, slots]
    before = jnp.where(k > 0, total[prev, g], 0)
    slot = jnp.argmax(jnp.cumsum(new, axis=-1) > (r - before)[..., None], axis=-1)
    nth = jnp.take_along_axis(started[k, :, g], slot[..., None], -1)[..., 0]  # 1 + rank in its slot
    k_end = _first_reaching(ended, nth, lambda c, m: c[m, slot, g])

    ii, jj = i[k, g], j[k, g]
    key = jnp.take_along_axis(_cell(arrays, scene, ii, jj), slot[None], 0)[0]
    lo, hi = _extent(arrays, scene, key, slot, ii, jj)
    category, instance = _labels(arrays, scene, key, slot)
    return _Runs(
        s0=jnp.where(found, s_in[k, g], jnp.inf),
        s1=jnp.where(k_end < n_steps, s_in[jnp.minimum(k_end, n_steps - 1), g], jnp.inf),
        lo=lo, hi=hi, face=face[k, g], category=category, instance=instance,
    )


def _nearest(runs: _Runs, height: float, slope, bound, early_stop: bool = True):
    """The nearest run each ray meets before ``bound`` [G, R] metres over the floor; rays rise
    ``slope`` [G, R] metres per metre from ``height``.

    Returns:
      (s, run, side): f32[G, R] distance, i32[G, R] index into the C runs (-1 for none), and
      bool[G, R] whether on the run's side face.
    """
    inv = _inverse_slope(slope)
    s0 = jnp.where(runs.lo >= runs.hi, jnp.inf, runs.s0)

    lo, hi = runs.lo - height, runs.hi - height

    def meet(c, best):
        s_best, run, side_best = best
        at = lambda a: jax.lax.dynamic_index_in_dim(a, c, axis=1)  # noqa: E731  ([G, 1])
        enter, hit, side = _enter(at(s0), at(runs.s1), at(lo), at(hi), inv)
        hit &= enter < s_best
        return (jnp.where(hit, enter, s_best), jnp.where(hit, c, run),
                jnp.where(hit, side, side_best))

    # the runs come in order along each walk, the missing ones (s0 = inf, never met) last; under
    # vmap a loop to a traced count would index by gathers: all runs then
    found = jnp.max(jnp.sum(jnp.isfinite(runs.s0), axis=1)) if early_stop else s0.shape[1]
    start = (bound, jnp.full(slope.shape, -1, jnp.int32), jnp.zeros(slope.shape, bool))
    s, run, side = jax.lax.fori_loop(0, found, meet, start)
    return s, run, side


def _floor(arrays: SceneArrays, scene, origin_xy, angle, height: float, slope, reach) -> jax.Array:
    """f32[G, R]: metres over the floor to where each ray meets the floor plane on a floor cell
    (inf: it does not, within ``reach``). ``origin_xy`` in grid cells, ``angle`` f32[G]."""
    H, W = arrays.shape
    dist = jnp.where(slope < 0, height / jnp.maximum(-slope, 1e-12), jnp.inf)
    dist = jnp.where(dist <= reach, dist, jnp.inf)
    along = jnp.where(jnp.isfinite(dist), dist, 0.0) / arrays.cell_size
    x = origin_xy[0] + along * jnp.cos(angle)[:, None]
    y = origin_xy[1] + along * jnp.sin(angle)[:, None]
    i, j = jnp.floor(y).astype(jnp.int32), jnp.floor(x).astype(jnp.int32)
    on = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    on &= arrays.floor[scene, jnp.clip(i, 0, H - 1), jnp.clip(j, 0, W - 1)]
    return jnp.where(on, dist, jnp.inf)


def _cast_columns(arrays, scene, origin_xy, angle, slope, bound, height: float, n_steps: int,
                  early_stop: bool = True):
    """Rays sharing a walk per group: ``angle`` f32[G], ``slope`` and ``bound`` f32[G, R].

    Returns:
      (s, category, instance, face), each [G, R]; s = bound and category 0 where no solid is met.
    """
    runs = _collect(arrays, scene, origin_xy, angle, height, n_steps, early_stop)
    s, run, side = _nearest(runs, height, slope, bound, early_stop)
    pick = lambda a: jnp.take_along_axis(a, jnp.maximum(run, 0), axis=1)  # noqa: E731
    met = run >= 0
    face = jnp.where(met & side, pick(runs.face), _Z_FACE)
    return s, jnp.where(met, pick(runs.category), 0), jnp.where(met, pick(runs.instance), 0), face


# ------------------------------------------------------------------------------ one walk per ray


def _march(arrays, scene, origin_xy, angle, slope, bound, height: float, n_steps: int):
    """Rays walking alone: ``angle``, ``slope`` and ``bound`` f32[G]. Each cell's solids are met
    as the walk enters it, and the walks stop once every ray has met something nearer than where
    it is or has left the grid.

    Returns:
      (s, category, instance, face), each [G]; s = bound and category 0 where no solid is met.
    """
    G = angle.shape[0]
    dda = _dda(origin_xy, angle, arrays.cell_size)
    inv = _inverse_slope(slope)
    slot = jnp.arange(1 + arrays.band_instance.shape[1])[:, None]

    H, W = arrays.shape

    def advance(carry):
        k, count, s_in, face_in, _, best = carry
        i, j, s_out, cross_x, count = _dda_step(dda, count)
        key = _cell(arrays, scene, i, j)  # [slots, G]
        lo, hi = _extent(arrays, scene, key, slot, i, j)
        enter, hit, side = _enter(s_in, s_out, lo - height, hi - height, inv)
        enter = jnp.where(hit & (key != 0) & (lo < hi), enter, jnp.inf)
        q = jnp.argmin(enter, axis=0)
        take = lambda a: jnp.take_along_axis(a, q[None], 0)[0]  # noqa: E731
        nearer = take(enter) < best[0]
        face = jnp.where(take(side), face_in, _Z_FACE)
        best = tuple(jnp.where(nearer, new, old)
                     for new, old in zip((take(enter), take(key), q, face), best))
        inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        return k + 1, count, s_out, jnp.where(cross_x, _X_FACE, _Y_FACE), inside, best

    def going(carry):
        # a walk that has left the grid never comes back to it
        k, _, s_in, _, inside, best = carry
        return (k < n_steps) & jnp.any(inside & (s_in < best[0]))

    best = (bound, jnp.zeros(G), jnp.zeros(G, jnp.int32), jnp.full(G, _Z_FACE))
    start = (0, jnp.zeros((2, G), jnp.int32), jnp.zeros(G), jnp.full(G, _X_FACE), jnp.ones(G, bool),
             best)
    s, key, q, face = jax.lax.while_loop(going, advance, start)[-1]
    met = s < bound
    category, instance = _labels(arrays, scene, key, q)
    return s, jnp.where(met, category, 0), jnp.where(met, instance, 0), face


# ------------------------------------------------------------------------------ frames


def _cast(arrays: SceneArrays, scene, pose, turn, speed, slope, camera: CameraConfig, n_steps: int,
          early_stop: bool = True):
    """Cast G groups of R rays sharing a horizontal direction: ``turn`` f32[G] radians from the
    yaw, ``speed`` and ``slope`` f32[G, R] (see ``_ray_table``); R = 1 marches each ray alone.

    Returns:
      (depth f32, category i32, instance i32, face i32), each [G, R]; depth 0 for no hit.
    """
    origin_xy = (pose[:2] - arrays.origin[scene]) / arrays.cell_size
    angle = pose[2] + turn
    reach = camera.max_depth * speed
    height = camera.camera_height
    floor = _floor(arrays, scene, origin_xy, angle, height, slope, reach)
    bound = jnp.minimum(floor, reach * (1 + 1e-6))
    if slope.shape[1] == 1:
        out = _march(arrays, scene, origin_xy, angle, slope[:, 0], bound[:, 0], height, n_steps)
        s, category, instance, face = (a[:, None] for a in out)
    else:
        s, category, instance, face = _cast_columns(arrays, scene, origin_xy, angle, slope, bound,
                                                    height, n_steps, early_stop)
    on_floor = (category == 0) & jnp.isfinite(floor)
    seen = (category != 0) | on_floor
    depth = jnp.where(seen, s / speed, 0.0)
    return depth, jnp.where(on_floor, FLOOR, category), instance, jnp.where(on_floor, _Z_FACE, face)


def _shade(depth, category, face, camera: CameraConfig) -> jax.Array:
    """u8[..., 3]: the palette colour, Lambert-lit by the hit face's normal (both sides lit) and
    dimmed with distance; black where nothing was hit."""
    colours = jnp.asarray(palette(), jnp.float32)[category]
    lambert = jnp.asarray(np.abs(_LIGHT), jnp.float32)[face]
    light = (_AMBIENT + (1 - _AMBIENT) * lambert) * (1 - _FOG * depth / camera.max_depth)
    return jnp.clip(jnp.round(colours * light[..., None]), 0, 255).astype(jnp.uint8)


def render(arrays: SceneArrays, scene_index, pose,
           camera: CameraConfig = CameraConfig(), early_stop: bool = True) -> Observation:
    """Render one episode's view (jitted; new poses and scenes do not recompile).

    Args:
      arrays: the stacked scenes.
      scene_index: i32[], which scene.
      pose: f32[3], the agent's (x, y, yaw).
      camera: the camera (static).
      early_stop: (static) the column walks stop once nothing more can be seen, the same frame
        faster; pass False under ``vmap``, where the loop would wait for the batch's slowest.

    Returns:
      An ``Observation`` of ``[h, w]`` images.
    """
    return _render(arrays, jnp.asarray(scene_index, jnp.int32), jnp.asarray(pose, jnp.float32), camera,
                   early_stop)


def render_batch(arrays: SceneArrays, scene_index, poses,
                 camera: CameraConfig = CameraConfig()) -> Observation:
    """Render B episodes' views: ``scene_index`` i32[B], ``poses`` f32[B, 3]; an ``Observation``
    of ``[B, h, w]`` images (jitted). The scenes are shared, not copied per episode.

    At pitch 0 the episodes are vectorised; at other pitches they run one after another, since
    each pixel's march stops when its view is resolved and a vectorised batch would wait for the
    slowest."""
    return _render_batch(arrays, jnp.asarray(scene_index, jnp.int32), jnp.asarray(poses, jnp.float32),
                         camera)


@functools.partial(jax.jit, static_argnames=("camera", "early_stop"))
def _render(arrays: SceneArrays, scene, pose, camera: CameraConfig, early_stop: bool = True
            ) -> Observation:
    turn, speed, slope = _ray_table(camera)
    n_steps = _walk_steps(camera, arrays.cell_size, float(speed.max()))
    cast = functools.partial(_cast, arrays, scene, pose, camera=camera, n_steps=n_steps,
                             early_stop=early_stop)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    if camera.pitch_deg == 0:
        # every pixel of a column shares the column's horizontal direction: one walk per column
        out = cast(f32(turn[0]), f32(speed.T), f32(slope.T))
        depth, category, instance, face = (a.T for a in out)
    else:
        # each pixel walks alone, _ROWS_PER_MARCH rows at a time (the last rows repeated to fill)
        chunks = -(-camera.height // _ROWS_PER_MARCH)
        rows = np.minimum(np.arange(chunks * _ROWS_PER_MARCH), camera.height - 1)
        chunked = lambda a: f32(a[rows].reshape(chunks, -1))  # noqa: E731
        chunk = lambda r: cast(r[0], r[1][:, None], r[2][:, None])  # noqa: E731
        out = jax.lax.map(chunk, (chunked(turn), chunked(speed), chunked(slope)))
        image = lambda a: a.reshape(-1, camera.width)[: camera.height]  # noqa: E731
        depth, category, instance, face = (image(a) for a in out)
    return Observation(
        depth=depth,
        category=category,
        instance=instance,
        rgb=_shade(depth, category, face, camera),
        K=jnp.asarray(camera.intrinsics()),
        camera_pose=camera_pose(pose, camera),
    )


@functools.partial(jax.jit, static_argnames="camera")
def _render_batch(arrays: SceneArrays, scenes, poses, camera: CameraConfig) -> Observation:
    if camera.pitch_deg == 0:
        return jax.vmap(lambda sp: _render(arrays, sp[0], sp[1], camera, early_stop=False))(
            (scenes, poses))
    one = lambda sp: _render(arrays, sp[0], sp[1], camera)  # noqa: E731
    return jax.lax.map(one, (scenes, poses))
