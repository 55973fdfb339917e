"""The simulated foundation model: the renderer's ground truth, degraded as a real model degrades it.

It is not a model. It stands in for VGGT (depth and cameras) and GroundingDINO + SAM (masks) in
simulation, where those cannot run at batch speed, and says so in its ``description``. What it
does to the truth, every rate in ``SimulatedPerceptionConfig``:

Geometry (``SimulatedGeometry``), per stage:
- an unknown similarity between the world and the model frame: scale ``s`` log-uniform in
  ``scale_range``; the frame ``random`` (uniform rotation, Gaussian translation), ``first_camera``
  (VGGT's convention: the first frame's camera is the origin) or ``world``. A world point ``x``
  is ``M x`` in the model frame, ``M = [s R | t]``; depth is in model units (``s`` times metres)
  and the cameras stay rigid: ``cam_to_model = M cam_to_world diag(1/s, 1/s, 1/s, 1)``.
- flying pixels at depth discontinuities: a fraction of the pixels next to a jump take a depth
  between the foreground's and the background's (what feed-forward models do at object borders).
  A jump is where inverse depth, which is affine in (u, v) on any plane, bends by more than
  ``edge_threshold`` of itself between neighbours: floors seen at grazing angles are not edges.
- Gaussian noise with ``sigma = noise_base + noise_quadratic * z^2`` (metres, z the true depth).
- dropped pixels (a model's low-confidence pixels) and a maximum range: both become 0 (invalid).

Masks (``SimulatedSegmentation``), per frame, from the renderer's instance and category ids:
- one detection per visible object instance, one for the floor; walls and doors are not prompted.
- missed detections: probability ``miss_rate + small_miss_rate * exp(-area / small_area) +
  far_miss_rate * min(z / far_distance, 1)`` (area in pixels, z the instance's mean depth).
- label confusions within ``SIMILAR_CATEGORIES`` with probability ``confusion_rate``.
- mask borders eroded by ``erode_px``; masks smaller than ``min_area`` afterwards are dropped.
- groups from the episode's prompts: the main target and sub-targets are TARGET (a confused label
  that names a prompt is a false target, as a real detector makes one), the rest OBJECT.
- scores uniform in ``score_range`` (the floor gets its top).

Random streams: each episode draws from its own ``torch.Generator`` seeded from (episode seed,
stage index, stream), one stream for geometry and one for masks, and draws frame by frame in a
fixed order, so its results depend neither on the other episodes in the batch nor on padding
frames after its stage's end.

Legend as in ``perception.types``; ``M`` instance ids + 1 (the floor's label is ``M``), ``N``
frames of a batch (``B * T``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
import torch

from eval.world.scenes.vocabulary import CATEGORIES, FLOOR, category_id

from ..morphology import window_max, window_min
from ..types import FLOOR_GROUP, OBJECT, TARGET, Detections, GeometryPrediction, StageFrames

__all__ = ["SIMILAR_CATEGORIES", "SIMULATED_DESCRIPTION", "ORACLE_DESCRIPTION", "RenderedStage",
           "SimulatedPerceptionConfig", "SimulatedGeometryPrediction", "SimulatedGeometry",
           "SimulatedSegmentation", "depth_edges"]

SIMULATED_DESCRIPTION = ("simulated from the renderer's ground truth with configured noise; stands in "
                         "for VGGT + GroundingDINO/SAM")
ORACLE_DESCRIPTION = ("the renderer's ground truth without noise, misses or confusions (an upper "
                      "bound; not a model)")

# Categories an open-vocabulary detector mistakes for one another; a confused label is drawn
# uniformly from the other members of its group.
SIMILAR_CATEGORIES: tuple[tuple[str, ...], ...] = (
    ("chair", "stool", "seating", "sofa"),
    ("table", "desk", "counter", "nightstand"),
    ("tv_monitor", "laptop", "picture"),
    ("cabinet", "chest_of_drawers", "dresser", "shelf", "tv_stand"),
    ("plant", "vase"),
    ("cushion", "pillow"),
    ("stove", "oven", "microwave"),
    ("shower", "bathtub"),
    ("towel", "clothes"),
)

_GEOMETRY_STREAM, _MASK_STREAM = 0, 1
_MIN_DEPTH = 1e-3  # metres: noise never pushes a valid depth to or below zero
_MODEL_FRAMES = ("random", "first_camera", "world")


@dataclasses.dataclass(frozen=True)
class SimulatedPerceptionConfig:
    """Every rate of the simulated foundation model (module docstring); ``oracle()`` is perfect.

    Defaults are judgement calls for a 160x120 camera, not fits to a model: VGGT's relative depth
    error indoors is a few percent at 2-3 m, hence sigma = 1 cm + 1 cm/m^2 z^2 (3 cm at 1.5 m,
    10 cm at 3 m); a zero-shot detector misses about one in ten clear objects and more of the small
    and far ones; a one-pixel erosion at this size matches SAM's border uncertainty and keeps
    flying pixels out of masks.

    Attributes:
      model_frame: "random", "first_camera" or "world" (module docstring).
      scale_range: (lo, hi), the model units per metre, drawn log-uniformly.
      translation_std: model units, the random frame's origin offset per axis.
      noise_base, noise_quadratic: sigma = noise_base + noise_quadratic * z^2, metres.
      edge_threshold: relative bend of inverse depth that marks a depth discontinuity.
      flying_pixel_rate: fraction of discontinuity pixels that take an in-between depth.
      drop_rate: fraction of valid pixels dropped (0).
      max_range: metres; depth beyond becomes 0.
      miss_rate, small_miss_rate, far_miss_rate: the miss probability's terms.
      small_area: pixels; the small-instance term's scale.
      far_distance: metres; the far term's full distance.
      confusion_rate: probability that a confusable instance gets a similar category's label.
      erode_px: pixels eroded from every mask's border (the image border does not erode).
      min_area: pixels a mask needs after erosion.
      score_range: (lo, hi) of the uniform detection scores.
    """

    model_frame: str = "random"
    scale_range: tuple[float, float] = (0.5, 2.0)
    translation_std: float = 2.0
    noise_base: float = 0.01
    noise_quadratic: float = 0.01
    edge_threshold: float = 0.05
    flying_pixel_rate: float = 0.3
    drop_rate: float = 0.01
    max_range: float = 8.0
    miss_rate: float = 0.1
    small_miss_rate: float = 0.4
    small_area: float = 100.0
    far_miss_rate: float = 0.2
    far_distance: float = 8.0
    confusion_rate: float = 0.1
    erode_px: int = 1
    min_area: int = 20
    score_range: tuple[float, float] = (0.4, 0.95)

    def __post_init__(self):
        rates = dict(flying_pixel_rate=self.flying_pixel_rate, drop_rate=self.drop_rate,
                     miss_rate=self.miss_rate, small_miss_rate=self.small_miss_rate,
                     far_miss_rate=self.far_miss_rate, confusion_rate=self.confusion_rate)
        bad = {k: v for k, v in rates.items() if not 0.0 <= v <= 1.0}
        if bad:
            raise ValueError(f"SimulatedPerceptionConfig rates must lie in [0, 1]: {bad}")
        if self.model_frame not in _MODEL_FRAMES:
            raise ValueError(f"model_frame must be one of {_MODEL_FRAMES}, got {self.model_frame!r}")
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"scale_range must satisfy 0 < lo <= hi: {self.scale_range}")
        lo, hi = self.score_range
        if not 0 <= lo <= hi <= 1:
            raise ValueError(f"score_range must satisfy 0 <= lo <= hi <= 1: {self.score_range}")
        if self.erode_px < 0 or self.min_area < 1 or self.small_area <= 0 or self.far_distance <= 0:
            raise ValueError("SimulatedPerceptionConfig needs erode_px >= 0, min_area >= 1 and "
                             "positive small_area and far_distance")
        if min(self.noise_base, self.noise_quadratic, self.translation_std, self.edge_threshold) < 0 \
                or not self.max_range > 0:
            raise ValueError("SimulatedPerceptionConfig noise terms, translation_std and "
                             "edge_threshold must be >= 0 and max_range > 0")

    @classmethod
    def oracle(cls) -> "SimulatedPerceptionConfig":
        """The perfect setting (upper bounds): the world frame, exact depth, every visible
        instance detected with its true label and full mask, score 1."""
        return cls(model_frame="world", scale_range=(1.0, 1.0), translation_std=0.0, noise_base=0.0,
                   noise_quadratic=0.0, flying_pixel_rate=0.0, drop_rate=0.0, max_range=math.inf,
                   miss_rate=0.0, small_miss_rate=0.0, far_miss_rate=0.0, confusion_rate=0.0,
                   erode_px=0, min_area=1, score_range=(1.0, 1.0))


@dataclasses.dataclass
class RenderedStage:
    """The renderer's observations of one stage, as torch tensors (what the simulated backend reads).

    Attributes:
      depth: f32[B, T, h, w], metres of z-depth, 0 for no hit.
      category: i64[B, T, h, w], vocabulary ids.
      instance: i64[B, T, h, w], object instance ids (0 structure or void).
      rgb: u8[B, T, h, w, 3].
      K: f32[B, T, 3, 3].
      camera_pose: f32[B, T, 4, 4], world-from-camera (OpenCV axes).
      episode_seed: i64[B], each episode's seed (>= 0).
      stage_index: i64[B], the stage's index within its episode (>= 0).
    """

    depth: torch.Tensor
    category: torch.Tensor
    instance: torch.Tensor
    rgb: torch.Tensor
    K: torch.Tensor
    camera_pose: torch.Tensor
    episode_seed: torch.Tensor
    stage_index: torch.Tensor

    @classmethod
    def from_observations(cls, observations, episode_seed, stage_index) -> "RenderedStage":
        """Convert ``eval.world.sim.render`` observations (JAX or numpy arrays, shared through DLPack).

        Args:
          observations: one ``Observation`` of ``[B, T, ...]`` arrays, or a sequence of T
            ``Observation``s of ``[B, ...]`` arrays (one per frame, as ``render_batch`` returns).
          episode_seed, stage_index: int[B] (anything ``torch.as_tensor`` takes).
        """
        fields = ("depth", "category", "instance", "rgb", "K", "camera_pose")
        if hasattr(observations, "depth"):
            arrays = {f: _torch(getattr(observations, f)) for f in fields}
        else:
            arrays = {f: torch.stack([_torch(getattr(o, f)) for o in observations], dim=1)
                      for f in fields}
        return cls(depth=arrays["depth"].float(), category=arrays["category"].long(),
                   instance=arrays["instance"].long(), rgb=arrays["rgb"], K=arrays["K"].float(),
                   camera_pose=arrays["camera_pose"].float(),
                   episode_seed=torch.as_tensor(episode_seed, dtype=torch.int64).reshape(-1),
                   stage_index=torch.as_tensor(stage_index, dtype=torch.int64).reshape(-1))

    def stage_frames(self, camera_height: float, valid: torch.Tensor | None = None) -> StageFrames:
        """The ``StageFrames`` a robot would have: the images, exact odometry (the renderer's
        poses), ``valid`` bool[B, T] (all frames by default) and the camera height."""
        B, T = self.depth.shape[:2]
        valid = torch.ones(B, T, dtype=torch.bool) if valid is None else valid
        return StageFrames(rgb=self.rgb, cam_to_world=self.camera_pose, valid=valid,
                           camera_height=torch.full((B,), float(camera_height)))


@dataclasses.dataclass
class SimulatedGeometryPrediction(GeometryPrediction):
    """A ``GeometryPrediction`` that also carries the similarity it hid, for tests and evaluation
    reports only: the perception pipeline must not read these (a real model has no such fields).

    Attributes:
      model_from_world: f32[B, 4, 4], ``M = [s R | t]``: a world point x is ``M x`` in the model
        frame.
      scale: f32[B], ``s``, model units per metre.
    """

    model_from_world: torch.Tensor | None = None
    scale: torch.Tensor | None = None


def _torch(a) -> torch.Tensor:
    """A torch view of a JAX / numpy array (DLPack shares the buffer on CPU), tensors as they are."""
    return a if isinstance(a, torch.Tensor) else torch.from_dlpack(a)


def _generator(seed: int, stage: int, stream: int) -> torch.Generator:
    """The random stream of one episode's stage; SeedSequence mixes the three integers."""
    if seed < 0 or stage < 0:
        raise ValueError(f"episode seeds and stage indices must be >= 0, got {seed}, {stage}")
    state = np.random.SeedSequence([seed, stage, stream]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state) & (2**63 - 1))


def _generators(stage: RenderedStage, stream: int) -> list[torch.Generator]:
    return [_generator(int(s), int(k), stream) for s, k in zip(stage.episode_seed, stage.stage_index)]


def _per_frame(generators: Sequence[torch.Generator], T: int, specs, draw) -> list[torch.Tensor]:
    """One tensor [B, T, *shape] per ``(shape, dtype)`` of ``specs``, filled by
    ``draw(generator, *its frame's slices)`` episode by episode and frame after frame: the first
    frames' draws never depend on how many frames follow."""
    out = [torch.empty((len(generators), T, *shape), dtype=dtype) for shape, dtype in specs]
    for b, g in enumerate(generators):
        for t in range(T):
            draw(g, *(x[b, t] for x in out))
    return out


def _require_stage(observations, frames: StageFrames, backend: str) -> RenderedStage:
    if not isinstance(observations, RenderedStage):
        raise ValueError(f"the {backend} backend reads the renderer's ground truth: pass "
                         "observations=RenderedStage(...) (real backends read frames.rgb instead)")
    if observations.depth.shape[:2] != frames.valid.shape:
        raise ValueError(f"observations cover {tuple(observations.depth.shape[:2])} frames, "
                         f"frames.valid {tuple(frames.valid.shape)}")
    return observations


# ------------------------------------------------------------------------------ geometry


def _rotation(q: torch.Tensor) -> torch.Tensor:
    """f64[3, 3] from a quaternion f64[4] (w, x, y, z), normalised here: a normalised Gaussian
    quaternion gives a uniformly random rotation."""
    w, x, y, z = (q / q.norm()).tolist()
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]],
                        dtype=torch.float64)


def _similarity(config: SimulatedPerceptionConfig, g: torch.Generator, first_pose: torch.Tensor):
    """One stage's model frame: (M f64[4, 4], s), x_model = M x_world.

    ``first_pose`` f32[4, 4] is the stage's first camera (world-from-camera), for "first_camera".
    """
    lo, hi = config.scale_range
    s = math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * float(torch.rand(1, generator=g)))
    M = torch.eye(4, dtype=torch.float64)
    if config.model_frame == "random":
        M[:3, :3] = _rotation(torch.randn(4, generator=g, dtype=torch.float64))
        M[:3, 3] = config.translation_std * torch.randn(3, generator=g, dtype=torch.float64)
    elif config.model_frame == "first_camera":
        M = torch.linalg.inv(first_pose.double())
        M[:3, 3] *= s  # its origin at the camera, in model units
    M[:3, :3] *= s
    return M, s


def depth_edges(depth: torch.Tensor, threshold: float):
    """Depth discontinuities and the depth range around them.

    A pixel is on an edge where, along a row or a column, inverse depth bends by more than
    ``threshold`` times its own value over the pixel and its two neighbours (all valid). Inverse
    depth is affine in (u, v) on any plane, so planes (a floor at a grazing angle) have no edges.

    Args:
      depth: f32[..., h, w], 0 where invalid.
      threshold: the relative bend.

    Returns:
      (edge bool, lo f32, hi f32), each [..., h, w]: the edge mask and the smallest and largest
      valid depth in each pixel's 3x3 window.
    """
    shape = depth.shape
    z = depth.reshape(-1, *shape[-2:])
    valid = z > 0
    inv = torch.where(valid, 1.0 / z.clamp(min=_MIN_DEPTH), 0.0)

    def bend(dim: int) -> torch.Tensor:
        """The bend at the pixels with both neighbours along ``dim``; 0 elsewhere."""
        n = z.shape[dim]
        part = lambda x, start: x.narrow(dim, start, n - 2)  # noqa: E731
        ok = part(valid, 0) & part(valid, 1) & part(valid, 2)
        out = torch.zeros_like(inv)
        out.narrow(dim, 1, n - 2).copy_(torch.where(
            ok, (part(inv, 0) - 2 * part(inv, 1) + part(inv, 2)).abs(), 0.0))
        return out

    edge = valid & (torch.maximum(bend(-2), bend(-1)) > threshold * inv)
    hi = window_max(z, 1)
    lo = window_min(torch.where(valid, z, math.inf), 1)
    return edge.reshape(shape), lo.reshape(shape), hi.reshape(shape)


def _degrade_depth(config: SimulatedPerceptionConfig, depth: torch.Tensor,
                   generators: Sequence[torch.Generator]) -> torch.Tensor:
    """Flying pixels, noise, dropped pixels and the range on the true depth f32[B, T, h, w];
    metres, 0 invalid."""
    B, T, h, w = depth.shape
    eps, u = _per_frame(generators, T, [((h, w), torch.float32), ((3, h, w), torch.float32)],
                        lambda g, e, v: (torch.randn(h, w, generator=g, out=e),
                                         torch.rand(3, h, w, generator=g, out=v)))
    valid = depth > 0
    edge, lo, hi = depth_edges(depth, config.edge_threshold)
    flying = edge & (u[:, :, 0] < config.flying_pixel_rate)
    z = torch.where(flying, lo + u[:, :, 1] * (hi - lo), depth)
    sigma = config.noise_base + config.noise_quadratic * depth**2
    z = torch.where(valid, (z + sigma * eps).clamp(min=_MIN_DEPTH), 0.0)
    return torch.where((u[:, :, 2] < config.drop_rate) | (z > config.max_range), 0.0, z)


class SimulatedGeometry:
    """The simulated geometry model (module docstring): ``predict`` needs the ``RenderedStage``."""

    def __init__(self, config: SimulatedPerceptionConfig = SimulatedPerceptionConfig(),
                 name: str = "simulated"):
        self.config = config
        self.name = name
        self.description = ORACLE_DESCRIPTION if name == "oracle" else SIMULATED_DESCRIPTION

    def predict(self, frames: StageFrames, observations: RenderedStage | None = None
                ) -> SimulatedGeometryPrediction:
        """Depth and cameras in a hidden per-stage model frame; invalid frames get depth 0.

        Returns:
          A ``SimulatedGeometryPrediction``: ``depth`` f32[B, T, h, w] model units, ``K`` the
          renderer's, ``cam_to_model`` f32[B, T, 4, 4], and the hidden similarity.
        """
        stage = _require_stage(observations, frames, self.name)
        generators = _generators(stage, _GEOMETRY_STREAM)
        first = frames.valid.long().argmax(dim=1)  # the first valid frame (0 if none)
        similarities = [_similarity(self.config, g, stage.camera_pose[b, first[b]])
                        for b, g in enumerate(generators)]
        M = torch.stack([m for m, _ in similarities])
        s = torch.tensor([s for _, s in similarities], dtype=torch.float64)
        depth = _degrade_depth(self.config, stage.depth, generators)
        depth = torch.where(frames.valid[..., None, None], depth * s.float()[:, None, None, None], 0.0)
        unscale = torch.diag_embed(torch.stack([1 / s, 1 / s, 1 / s, torch.ones_like(s)], dim=-1))
        cam_to_model = M[:, None] @ stage.camera_pose.double() @ unscale[:, None]
        return SimulatedGeometryPrediction(depth=depth, K=stage.K.clone(),
                                           cam_to_model=cam_to_model.float(),
                                           model_from_world=M.float(), scale=s.float())


# ------------------------------------------------------------------------------ masks


def _confusion_table() -> tuple[torch.Tensor, torch.Tensor]:
    """(partners i64[C, G], count i64[C]): per category the others of its similar group (-1
    padded), and how many."""
    C = len(CATEGORIES)
    G = max(len(group) for group in SIMILAR_CATEGORIES) - 1
    partners = torch.full((C, G), -1, dtype=torch.int64)
    count = torch.zeros(C, dtype=torch.int64)
    for group in SIMILAR_CATEGORIES:
        ids = [category_id(name) for name in group]
        for i in ids:
            others = [j for j in ids if j != i]
            partners[i, : len(others)] = torch.tensor(others)
            count[i] = len(others)
    return partners, count


def _erode(labels: torch.Tensor, k: int) -> torch.Tensor:
    """i64[N, h, w] label map with each region's border eroded by ``k`` pixels (to 0): a pixel
    stays where its (2k+1)^2 window holds its label only. The image border does not erode."""
    if k == 0:
        return labels
    small = labels.int()  # the same comparison on half the bytes (ids are far below 2^31)
    return torch.where(window_max(small, k) == window_min(small, k), labels, 0)


def _per_label(labels: torch.Tensor, values: torch.Tensor | None, n: int) -> torch.Tensor:
    """f64[N, n]: the sum of ``values`` [N, h, w] (None: the pixel count) over each frame's
    pixels of each label < n."""
    N = labels.shape[0]
    key = (torch.arange(N)[:, None, None] * n + labels).reshape(-1)
    weights = None if values is None else values.reshape(-1).double()
    return torch.bincount(key, weights=weights, minlength=N * n).reshape(N, n).double()


def _target_table(prompts: Sequence[Sequence[str]]) -> torch.Tensor:
    """bool[B, C]: each episode's prompted categories (main target and sub-targets)."""
    table = torch.zeros(len(prompts), len(CATEGORIES), dtype=torch.bool)
    for b, names in enumerate(prompts):
        for name in names:
            table[b, category_id(name)] = True
    return table


class SimulatedSegmentation:
    """The simulated detector + segmenter (module docstring): ``detect`` needs the
    ``RenderedStage``."""

    def __init__(self, config: SimulatedPerceptionConfig = SimulatedPerceptionConfig(),
                 name: str = "simulated"):
        self.config = config
        self.name = name
        self.description = ORACLE_DESCRIPTION if name == "oracle" else SIMULATED_DESCRIPTION
        self._partners, self._partner_count = _confusion_table()

    def detect(self, frames: StageFrames, prompts: Sequence[Sequence[str]],
               observations: RenderedStage | None = None) -> Detections:
        """Masks per frame: the floor first (detection 1 when seen), then the detected instances by
        id. Invalid frames have no detections.

        Args:
          frames: the stage (``valid`` is read).
          prompts: per episode, the target and sub-target category names.
          observations: the renderer's ground truth.
        """
        stage = _require_stage(observations, frames, self.name)
        if len(prompts) != frames.valid.shape[0]:
            raise ValueError(f"prompts has {len(prompts)} episodes, the stage {frames.valid.shape[0]}")
        cfg = self.config
        B, T, h, w = stage.instance.shape
        N = B * T
        M = int(stage.instance.max()) + 1
        instance = stage.instance.reshape(N, h, w)
        category = stage.category.reshape(N, h, w)
        labels = torch.where(instance > 0, instance, torch.where(category == FLOOR, M, 0))
        kept = _erode(labels, cfg.erode_px)

        area = _per_label(labels, None, M + 1)
        kept_area = _per_label(kept, None, M + 1)
        mean_depth = _per_label(labels, stage.depth.reshape(N, h, w), M + 1) / area.clamp(min=1)
        true_category = torch.zeros(N * (M + 1), dtype=torch.int64).scatter_reduce(
            0, (torch.arange(N)[:, None, None] * (M + 1) + labels).reshape(-1), category.reshape(-1),
            "amax").reshape(N, M + 1)

        u = self._draws(stage, frames.valid, M).reshape(N, 4, M + 1)
        p_miss = (cfg.miss_rate + cfg.small_miss_rate * torch.exp(-area / cfg.small_area)
                  + cfg.far_miss_rate * (mean_depth / cfg.far_distance).clamp(max=1.0))
        valid = frames.valid.reshape(N, 1)
        detected = valid & (area > 0) & (u[:, 0] >= p_miss) & (kept_area >= cfg.min_area)
        detected[:, 0] = False
        floor_seen = valid[:, 0] & (kept_area[:, M] >= cfg.min_area)
        detected[:, M] = floor_seen

        n_partners = self._partner_count[true_category]
        confused = (u[:, 1] < cfg.confusion_rate) & (n_partners > 0)
        pick = (u[:, 2] * n_partners).long().clamp(max=self._partners.shape[1] - 1)
        confused_as = self._partners[true_category, pick]
        label_category = torch.where(confused, confused_as, true_category)
        lo, hi = cfg.score_range
        score = torch.where(torch.arange(M + 1) == M, hi, lo + (hi - lo) * u[:, 3].float())

        targets = _target_table(prompts).repeat_interleave(T, dim=0)  # [N, C]
        group = torch.where(targets.gather(1, label_category), TARGET, OBJECT)
        group[:, M] = FLOOR_GROUP
        return self._assemble(kept, detected, label_category, group, score, (B, T, h, w))

    def _draws(self, stage: RenderedStage, valid: torch.Tensor, M: int) -> torch.Tensor:
        """f64[B, T, 4, M + 1]: per frame and instance id, uniforms for (miss, confusion, the
        confused label, score). An episode draws for its own ids only (its largest in valid frames),
        so the draws do not depend on the other episodes."""
        B, T = valid.shape
        out = torch.ones(B, T, 4, M + 1, dtype=torch.float64)
        for b, g in enumerate(_generators(stage, _MASK_STREAM)):
            seen = stage.instance[b][valid[b]]
            m_b = int(seen.max()) + 1 if seen.numel() else 1
            (draws,) = _per_frame([g], T, [((4, m_b), torch.float64)], lambda gen, d: torch.rand(
                4, m_b, generator=gen, dtype=torch.float64, out=d))
            out[b, :, :, :m_b] = draws[0]
        return out

    @staticmethod
    def _assemble(kept, detected, category, group, score, shape) -> Detections:
        """Number each frame's detections (the floor, label M, first; then by id) and paint them.

        Args:
          kept: i64[N, h, w] eroded label map; detected: bool[N, M + 1]; category, group i64 and
          score f32, [N, M + 1], per label.
        """
        B, T, h, w = shape
        N, M1 = detected.shape
        order = torch.cat([detected[:, -1:], detected[:, :-1]], dim=1)  # the floor first
        index = torch.where(order, order.long().cumsum(1), 0)
        index = torch.cat([index[:, 1:], index[:, :1]], dim=1)  # back to label order
        D = int(index.max()) if N else 0
        segment = index.gather(1, kept.reshape(N, -1)).reshape(B, T, h, w)

        def table(values, fill, dtype):
            out = torch.full((N, D + 1), fill, dtype=dtype)
            out.scatter_(1, index, torch.where(detected, values, fill).to(dtype))
            out[:, 0] = fill
            return out.reshape(B, T, D + 1)

        return Detections(segment=segment, category=table(category, 0, torch.int64),
                          group=table(group, OBJECT, torch.int64),
                          score=table(score, 0.0, torch.float32),
                          floor=(kept.reshape(B, T, h, w) == M1 - 1) & (segment > 0))
