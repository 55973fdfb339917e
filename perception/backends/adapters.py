"""Adapters for the real perception models, behind the interfaces the simulated backend implements.

Each adapter wraps an injectable model callable with the real model's inputs and outputs (listed
per class, with where they were checked) and converts its outputs to ``GeometryPrediction`` or
``Detections``: resizing, coordinate conventions, box-to-mask prompting, thresholds. Without an
injected callable an adapter loads the real model, and only when its package is installed and it
is given local weights: nothing is downloaded (``local_files_only=True``, or torch hub's local
cache for LightGlue). ``BackendUnavailable`` names whatever is missing and how to get it.

Pixel convention: intrinsics put pixel centres at integer coordinates (OpenCV, as
``eval.world.sim.render`` does), so resizing an image by (sx, sy) maps u to (u + 0.5) sx - 0.5.
Legend as in ``perception.types``; ``S`` frames given to a model (an episode's valid frames),
``H', W'`` a model's image size, ``n`` detections of one detector call.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Callable, Sequence

import torch
import torch.nn.functional as F

from eval.world.scenes.vocabulary import CATEGORIES, DOOR, FLOOR, category_id

from ..types import FLOOR_GROUP, OBJECT, TARGET, Detections, GeometryPrediction, StageFrames

__all__ = ["BackendUnavailable", "DEFAULT_OBJECT_PROMPTS", "VGGTGeometry", "DepthAnything3Geometry",
           "GroundedSAMSegmentation", "LightGlueMatcher", "model_input_size", "rescale_intrinsics"]

# The general-object group's prompt: every object category but the catch-all.
DEFAULT_OBJECT_PROMPTS: tuple[str, ...] = tuple(n for n in CATEGORIES[DOOR + 1:] if n != "misc")
_PHRASES = {"tv_monitor": "tv"}  # names a detector reads better than the vocabulary's
_PAINT_ORDER = {FLOOR_GROUP: 0, OBJECT: 1, TARGET: 2}  # later groups paint over earlier ones


class BackendUnavailable(RuntimeError):
    """A real model's backend cannot load: its package or its local weights are missing."""


def _check_available(backend: str, package: str, install: str, paths: dict[str, object]) -> None:
    """Raise ``BackendUnavailable`` listing every missing piece: the package, and each weights
    option (name -> path) that is unset or absent."""
    problems = []
    if importlib.util.find_spec(package) is None:
        problems.append(f"the '{package}' package is not installed (install it with: {install})")
    for option, path in paths.items():
        if path is None:
            problems.append(f"no local weights: pass {option}=<path> (weights are never downloaded)")
        elif not Path(path).exists():
            problems.append(f"{option}={str(path)!r} does not exist")
    if problems:
        raise BackendUnavailable(f"the {backend} backend cannot load: " + "; ".join(problems))


# ------------------------------------------------------------------------------ image conversions


def model_input_size(h: int, w: int, long_side: int, multiple: int = 14) -> tuple[int, int]:
    """(H', W'): the image scaled so its longer side is ``long_side``, each side rounded to a
    multiple of ``multiple`` (the ViT patch), as VGGT's and Depth Anything 3's preprocessing do."""
    scale = long_side / max(h, w)
    return (max(multiple, round(h * scale / multiple) * multiple),
            max(multiple, round(w * scale / multiple) * multiple))


def _model_images(rgb: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """u8[S, h, w, 3] -> f32[S, 3, H', W'] in [0, 1], bilinear (antialiased when shrinking)."""
    x = rgb.permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) == size:
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)


def _resize_nearest(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[S, H', W'] -> [S, h, w], nearest: depth must not blend across edges, masks stay binary."""
    if tuple(x.shape[-2:]) == size:
        return x
    return F.interpolate(x[:, None].float(), size=size, mode="nearest-exact")[:, 0].to(x.dtype)


def rescale_intrinsics(K: torch.Tensor, from_hw: tuple[int, int],
                       to_hw: tuple[int, int]) -> torch.Tensor:
    """K [..., 3, 3] of an image of size ``from_hw`` for the same image resized to ``to_hw``."""
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    out = K.clone().float()
    out[..., 0, :] *= sx
    out[..., 1, :] *= sy
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def _cam_to_model(extrinsic: torch.Tensor) -> torch.Tensor:
    """f32[S, 4, 4]: the inverse of camera-from-world extrinsics [S, 3, 4]."""
    E = torch.eye(4, dtype=torch.float64).repeat(extrinsic.shape[0], 1, 1)
    E[:, :3] = torch.as_tensor(extrinsic, dtype=torch.float64)
    return torch.linalg.inv(E).float()


def _confident(conf: torch.Tensor, quantile: float) -> torch.Tensor:
    """bool[S, H', W']: pixels at or above their frame's ``quantile`` of confidence."""
    if quantile <= 0:
        return torch.ones_like(conf, dtype=torch.bool)
    cut = torch.quantile(conf.reshape(conf.shape[0], -1).float(), quantile, dim=1)
    return conf >= cut[:, None, None]


def _predict_episodes(frames: StageFrames, run: Callable, confidence_quantile: float
                      ) -> GeometryPrediction:
    """Run a multi-view model once per episode on its valid frames and assemble the batch.

    Args:
      frames: the stage.
      run: ``run(rgb u8[S, h, w, 3]) -> (depth [S, H', W'], conf [S, H', W'] or None,
        K [S, 3, 3] at (H', W'), extrinsic [S, 3, 4] camera-from-model)``.
      confidence_quantile: pixels below this quantile of their frame's confidence get depth 0.

    Returns:
      The prediction at the frames' size; invalid frames have depth 0, identity poses and the
      episode's first valid K (the identity where it has none).
    """
    B, T, h, w, _ = frames.rgb.shape
    depth = torch.zeros(B, T, h, w)
    K = torch.eye(3).repeat(B, T, 1, 1)
    pose = torch.eye(4).repeat(B, T, 1, 1)
    for b in range(B):
        idx = frames.valid[b].nonzero().squeeze(1)
        if idx.numel() == 0:
            continue
        d, conf, k, extrinsic = run(frames.rgb[b, idx])
        d = torch.as_tensor(d).float()
        if conf is not None:
            d = torch.where(_confident(torch.as_tensor(conf), confidence_quantile), d, 0.0)
        depth[b, idx] = _resize_nearest(d, (h, w))
        K[b] = rescale_intrinsics(torch.as_tensor(k)[:1], tuple(d.shape[-2:]), (h, w))
        K[b, idx] = rescale_intrinsics(torch.as_tensor(k), tuple(d.shape[-2:]), (h, w))
        pose[b, idx] = _cam_to_model(extrinsic)
    return GeometryPrediction(depth=depth, K=K, cam_to_model=pose)


# ------------------------------------------------------------------------------ geometry models


class VGGTGeometry:
    """VGGT (Wang et al., CVPR 2025; facebookresearch/vggt) as a geometry backend.

    The model callable: ``model(images)``, images f32[S, 3, H', W'] in [0, 1] (the longer side
    ``image_size``, sides multiples of 14, as ``vggt.utils.load_fn.load_and_preprocess_images``
    makes them), returns a dict with ``depth`` f32[1, S, H', W', 1], optionally ``depth_conf``
    f32[1, S, H', W'], ``extrinsic`` f32[1, S, 3, 4] camera-from-world (OpenCV) and ``intrinsic``
    f32[1, S, 3, 3] at (H', W'). That is ``VGGT.forward``'s dict (pose_enc, depth, depth_conf, ...)
    with ``pose_enc`` decoded by ``vggt.utils.pose_enc.pose_encoding_to_extri_intri(pose_enc,
    (H', W'))``, which the loader does; checked against the repository's README ("Detailed
    Usage") and vggt/models/vggt.py, vggt/utils/pose_enc.py. VGGT's world is its first camera's
    frame at its own scale: that is the model frame here. Its principal point is (W'/2, H'/2),
    half a pixel from the centre in this module's convention; kept as given.

    Args:
      model: the callable above; loaded from ``weights`` when None.
      weights: a local checkpoint: a Hugging Face snapshot directory (config + safetensors) or a
        ``model.pt`` state dict.
      device: where the loaded model runs.
      image_size: the longer side fed to the model (VGGT is trained at 518).
      confidence_quantile: pixels below this quantile of their frame's ``depth_conf`` become
        invalid (0 keeps all: the maps downstream weigh the evidence).
    """

    name = "vggt"

    def __init__(self, model: Callable | None = None, *, weights: str | Path | None = None,
                 device: str = "cpu", image_size: int = 518, confidence_quantile: float = 0.0):
        if model is None:
            _check_available("vggt", "vggt", "pip install git+https://github.com/facebookresearch/vggt",
                             {"weights": weights})
            model = _load_vggt(Path(weights), device)
        self.model = model
        self.image_size = image_size
        self.confidence_quantile = confidence_quantile
        self.description = "VGGT" + (f" from {weights}" if weights else " (injected model)")

    def predict(self, frames: StageFrames, observations=None) -> GeometryPrediction:
        """Depth and cameras in VGGT's frame per episode (``observations`` is not read)."""
        h, w = frames.rgb.shape[2:4]
        size = model_input_size(h, w, self.image_size)

        def run(rgb):
            out = self.model(_model_images(rgb, size))
            conf = out.get("depth_conf")
            return (out["depth"][0, ..., 0], None if conf is None else conf[0], out["intrinsic"][0],
                    out["extrinsic"][0])

        return _predict_episodes(frames, run, self.confidence_quantile)


def _load_vggt(weights: Path, device: str) -> Callable:
    """The VGGT callable of ``VGGTGeometry`` from a local checkpoint."""
    from vggt.models.vggt import VGGT
    from vggt.utils.pose_enc import pose_encoding_to_extri_intri

    if weights.is_dir():
        net = VGGT.from_pretrained(str(weights), local_files_only=True)
    else:
        net = VGGT()
        net.load_state_dict(torch.load(weights, map_location="cpu"))
    net = net.to(device).eval()

    def run(images):
        with torch.no_grad(), torch.autocast(device_type=torch.device(device).type,
                                             dtype=torch.bfloat16, enabled=device.startswith("cuda")):
            out = net(images.to(device))
        extrinsic, intrinsic = pose_encoding_to_extri_intri(out["pose_enc"], images.shape[-2:])
        return {"depth": out["depth"].float().cpu(), "depth_conf": out["depth_conf"].float().cpu(),
                "extrinsic": extrinsic.float().cpu(), "intrinsic": intrinsic.float().cpu()}

    return run


def _field(out, name: str):
    """A prediction's field, from an object (DA3's ``Prediction``) or a dict."""
    return out[name] if isinstance(out, dict) else getattr(out, name, None)


class DepthAnything3Geometry:
    """Depth Anything 3 (ByteDance-Seed/Depth-Anything-3) as a geometry backend.

    The model callable: ``model(images)``, a list of S u8[h, w, 3] numpy images, returns an object
    or dict with ``depth`` [S, H', W'], optionally ``conf`` [S, H', W'], ``extrinsics`` [S, 3, 4]
    camera-from-world (OpenCV) and ``intrinsics`` [S, 3, 3] at the processed size (H', W'), numpy
    or torch: ``DepthAnything3.inference(images, process_res=...)``'s ``Prediction``, which the
    loader calls (fields checked against the repository's README and api.py: processed_images,
    depth, conf, extrinsics, intrinsics). The model frame is DA3's, up to its own scale.

    Args:
      model: the callable above; loaded from ``weights`` when None.
      weights: a local Hugging Face snapshot directory of a multi-view DA3 model (DA3-LARGE,
        DA3NESTED-GIANT-LARGE, ...; the monocular ones return no cameras).
      device: where the loaded model runs.
      process_res: the processing resolution passed to ``inference`` (its default, 504).
      confidence_quantile: as ``VGGTGeometry``'s, on ``conf``.
    """

    name = "depth_anything_3"

    def __init__(self, model: Callable | None = None, *, weights: str | Path | None = None,
                 device: str = "cpu", process_res: int = 504, confidence_quantile: float = 0.0):
        if model is None:
            _check_available("depth_anything_3", "depth_anything_3",
                             "pip install git+https://github.com/ByteDance-Seed/Depth-Anything-3",
                             {"weights": weights})
            model = _load_depth_anything_3(Path(weights), device, process_res)
        self.model = model
        self.confidence_quantile = confidence_quantile
        self.description = "Depth Anything 3" + (f" from {weights}" if weights else " (injected model)")

    def predict(self, frames: StageFrames, observations=None) -> GeometryPrediction:
        """Depth and cameras in DA3's frame per episode (``observations`` is not read)."""

        def run(rgb):
            out = self.model([image.numpy() for image in rgb])
            extrinsics, intrinsics = _field(out, "extrinsics"), _field(out, "intrinsics")
            if extrinsics is None or intrinsics is None:
                raise ValueError("this Depth Anything 3 model returned no cameras; use a multi-view "
                                 "model (DA3-LARGE, DA3NESTED-GIANT-LARGE, ...)")
            return _field(out, "depth"), _field(out, "conf"), intrinsics, extrinsics

        return _predict_episodes(frames, run, self.confidence_quantile)


def _load_depth_anything_3(weights: Path, device: str, process_res: int) -> Callable:
    """The DA3 callable of ``DepthAnything3Geometry`` from a local snapshot."""
    from depth_anything_3.api import DepthAnything3

    net = DepthAnything3.from_pretrained(str(weights), local_files_only=True).to(device).eval()
    return lambda images: net.inference(images, process_res=process_res)


# ------------------------------------------------------------------------------ masks


def _phrase(category: str) -> str:
    """The text a detector is prompted with for a vocabulary name."""
    return _PHRASES.get(category, category.replace("_", " "))


def _match(label: str, phrases: Sequence[str]) -> int | None:
    """The index of the prompt phrase a detector's label names (most similar word sets, Jaccard;
    ties to the first), None when it shares no word with any: GroundingDINO returns the prompt's
    words its box matched, which may be part of a phrase or span two."""
    words = set(label.lower().split())
    best, best_score = None, 0.0
    for i, phrase in enumerate(phrases):
        mine = set(phrase.split())
        score = len(words & mine) / len(words | mine)
        if score > best_score:
            best, best_score = i, score
    return best


def _box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """f32[n, m] IoU of boxes (x0, y0, x1, y1) [n, 4] and [m, 4]."""
    lo = torch.maximum(a[:, None, :2], b[None, :, :2])
    hi = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (hi - lo).clamp(min=0).prod(-1)
    area = lambda x: (x[:, 2:] - x[:, :2]).clamp(min=0).prod(-1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None] - inter).clamp(min=1e-9)


def _suppress(boxes: torch.Tensor, iou: float) -> torch.Tensor:
    """bool[n]: greedy non-maximum suppression of boxes [n, 4] given best first."""
    overlap = _box_iou(boxes, boxes)
    keep = torch.ones(len(boxes), dtype=torch.bool)
    for i in range(len(boxes)):
        if keep[i]:
            keep[i + 1:] &= overlap[i, i + 1:] <= iou
    return keep


def _paint(masks: torch.Tensor, min_area: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Paint masks bool[n, h, w] in order (later on top) and number those left with ``min_area``
    pixels 1..k in painting order.

    Returns:
      (segment i64[h, w], kept i64[k]: the masks' indices).
    """
    n = masks.shape[0]
    segment = torch.zeros(masks.shape[1:], dtype=torch.int64)
    for i in range(n):
        segment[masks[i]] = i + 1
    keep = torch.bincount(segment.reshape(-1), minlength=n + 1)[1:] >= min_area
    renumber = torch.zeros(n + 1, dtype=torch.int64)
    renumber[1:][keep] = torch.arange(1, int(keep.sum()) + 1)
    return renumber[segment], keep.nonzero().squeeze(1)


class GroundedSAMSegmentation:
    """GroundingDINO boxes from text prompts, then SAM masks from those boxes (Grounded-SAM).

    Three inferences per frame, as the paper's: the episode's targets (main target and
    sub-targets: TARGET), the general objects (``object_prompts`` less the targets: OBJECT) and the
    floor (``floor_prompt``: FLOOR_GROUP), at most ``phrases_per_call`` phrases per detector call
    (GroundingDINO reads 256 text tokens). Boxes below ``box_threshold`` go; among target and
    object boxes, one overlapping a better box by IoU > ``nms_iou`` goes (targets rank above
    objects, then by score); labels naming no prompt go. SAM turns each box into a mask, and masks
    are painted floor first, then objects, then targets, each by ascending score, so a target
    keeps the pixels it shares; a mask left with fewer than ``min_area`` pixels goes.

    Model callables (the loader builds both from transformers):
      detector(image u8[h, w, 3], phrases list[str]) -> {"boxes": f32[n, 4] (x0, y0, x1, y1),
        pixels of the image, "scores": f32[n], "labels": list[str], the prompt words matched}:
        one image's result of ``GroundingDinoProcessor.post_process_grounded_object_detection``
        with ``target_sizes`` the image's size (checked in transformers' grounding_dino
        processing code and the Grounding DINO model card usage).
      segmenter(image u8[h, w, 3], boxes f32[n, 4]) -> {"masks": bool[n, h, w] or [n, 1, h, w]}:
        ``SamModel(..., multimask_output=False)`` then ``SamProcessor.image_processor.
        post_process_masks`` to the image's size (masks of another size are resized, nearest).

    Args:
      detector, segmenter: the callables; loaded from the weights when None.
      detector_weights: a local snapshot of a transformers GroundingDINO model
        (IDEA-Research/grounding-dino-tiny or -base).
      segmenter_weights: a local snapshot of a transformers SAM model (facebook/sam-vit-base, ...).
      device: where loaded models run.
      box_threshold, text_threshold: GroundingDINO's box and text-token thresholds (the
        Grounded-SAM demo's 0.35 and 0.25).
      nms_iou: the IoU above which the lesser of two object boxes goes.
      min_area: pixels a painted mask needs.
      object_prompts: the general objects' category names.
      floor_prompt: the floor's phrase.
      phrases_per_call: phrases per detector call.
    """

    name = "grounded_sam"

    def __init__(self, detector: Callable | None = None, segmenter: Callable | None = None, *,
                 detector_weights: str | Path | None = None,
                 segmenter_weights: str | Path | None = None,
                 device: str = "cpu", box_threshold: float = 0.35, text_threshold: float = 0.25,
                 nms_iou: float = 0.7, min_area: int = 20,
                 object_prompts: Sequence[str] = DEFAULT_OBJECT_PROMPTS, floor_prompt: str = "floor",
                 phrases_per_call: int = 16):
        missing = {}
        if detector is None:
            missing["detector_weights"] = detector_weights
        if segmenter is None:
            missing["segmenter_weights"] = segmenter_weights
        if missing:
            _check_available("grounded_sam", "transformers", "pip install transformers", missing)
        if detector is None:
            detector = _load_grounding_dino(Path(detector_weights), device, box_threshold,
                                            text_threshold)
        if segmenter is None:
            segmenter = _load_sam(Path(segmenter_weights), device)
        self.detector = detector
        self.segmenter = segmenter
        self.box_threshold = box_threshold
        self.nms_iou = nms_iou
        self.min_area = min_area
        self.object_prompts = tuple(object_prompts)
        self.floor_prompt = floor_prompt
        self.phrases_per_call = phrases_per_call
        self.description = "GroundingDINO + SAM" + (
            f" from {detector_weights} and {segmenter_weights}" if detector_weights else
            " (injected models)")

    def detect(self, frames: StageFrames, prompts: Sequence[Sequence[str]],
               observations=None) -> Detections:
        """Masks per valid frame (``observations`` is not read); invalid frames have none.

        Args:
          frames: the stage.
          prompts: per episode, the target and sub-target category names.
        """
        B, T, h, w, _ = frames.rgb.shape
        if len(prompts) != B:
            raise ValueError(f"prompts has {len(prompts)} episodes, the stage {B}")
        per_frame = {}
        for b in range(B):
            targets = list(dict.fromkeys(prompts[b]))
            for name in targets:
                category_id(name)  # an unknown name fails here, with the vocabulary's message
            for t in frames.valid[b].nonzero().squeeze(1).tolist():
                per_frame[b, t] = self._frame(frames.rgb[b, t], targets)
        D = max((len(c) for _, c, _, _ in per_frame.values()), default=0)
        segment = torch.zeros(B, T, h, w, dtype=torch.int64)
        category = torch.zeros(B, T, D + 1, dtype=torch.int64)
        group = torch.full((B, T, D + 1), OBJECT, dtype=torch.int64)
        score = torch.zeros(B, T, D + 1)
        for (b, t), (seg, cat, grp, sc) in per_frame.items():
            segment[b, t] = seg
            category[b, t, 1:len(cat) + 1] = torch.tensor(cat, dtype=torch.int64)
            group[b, t, 1:len(grp) + 1] = torch.tensor(grp, dtype=torch.int64)
            score[b, t, 1:len(sc) + 1] = torch.tensor(sc)
        floor = (group.gather(2, segment.reshape(B, T, -1)).reshape(B, T, h, w) == FLOOR_GROUP)
        return Detections(segment=segment, category=category, group=group, score=score,
                          floor=floor & (segment > 0))

    def _boxes(self, image: torch.Tensor, phrases: Sequence[str], ids: Sequence[int]):
        """Detector calls for ``phrases`` naming categories ``ids``, ``phrases_per_call`` at a time.

        Returns:
          (boxes f32[n, 4], scores f32[n], category ids list[int]) of the boxes above the box
          threshold whose label names a phrase.
        """
        boxes, scores, cats = [], [], []
        for start in range(0, len(phrases), self.phrases_per_call):
            chunk = list(phrases[start:start + self.phrases_per_call])
            out = self.detector(image, chunk)
            for box, s, label in zip(torch.as_tensor(out["boxes"]).float().reshape(-1, 4),
                                     torch.as_tensor(out["scores"]).float().reshape(-1), out["labels"]):
                k = _match(label, chunk)
                if s >= self.box_threshold and k is not None:
                    boxes.append(box)
                    scores.append(float(s))
                    cats.append(ids[start + k])
        return (torch.stack(boxes) if boxes else torch.zeros(0, 4)), torch.tensor(scores), cats

    def _frame(self, image: torch.Tensor, targets: list[str]):
        """One frame's detections: (segment i64[h, w], categories, groups, scores), the lists in
        detection order 1..k."""
        objects = [n for n in self.object_prompts if n not in targets]
        calls = ((TARGET, [_phrase(n) for n in targets], [category_id(n) for n in targets]),
                 (OBJECT, [_phrase(n) for n in objects], [category_id(n) for n in objects]),
                 (FLOOR_GROUP, [self.floor_prompt], [FLOOR]))
        boxes, scores, cats, groups = [], [], [], []
        for grp, phrases, ids in calls:
            b, s, c = self._boxes(image, phrases, ids)
            boxes.append(b)
            scores.append(s)
            cats += c
            groups += [grp] * len(c)
        if not cats:
            return torch.zeros(image.shape[:2], dtype=torch.int64), [], [], []
        boxes, scores = torch.cat(boxes), torch.cat(scores)

        # targets and objects compete in one suppression (targets first, then by score), floor
        # boxes among themselves
        rank = sorted(range(len(cats)), key=lambda i: (groups[i] != TARGET, -float(scores[i])))
        kept = []
        for is_floor in (False, True):
            r = [i for i in rank if (groups[i] == FLOOR_GROUP) == is_floor]
            kept += [r[j] for j in _suppress(boxes[r], self.nms_iou).nonzero().squeeze(1).tolist()]
        order = sorted(kept, key=lambda i: (_PAINT_ORDER[groups[i]], float(scores[i])))

        masks = torch.as_tensor(self.segmenter(image, boxes[order])["masks"]).bool()
        masks = _resize_nearest(masks.reshape(-1, *masks.shape[-2:]), tuple(image.shape[:2]))
        segment, painted = _paint(masks, self.min_area)
        painted = [order[i] for i in painted.tolist()]
        return (segment, [cats[i] for i in painted], [groups[i] for i in painted],
                [float(scores[i]) for i in painted])


def _load_grounding_dino(weights: Path, device: str, box_threshold: float,
                         text_threshold: float) -> Callable:
    """The detector callable of ``GroundedSAMSegmentation`` from a local transformers snapshot."""
    from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

    processor = AutoProcessor.from_pretrained(str(weights), local_files_only=True)
    net = AutoModelForZeroShotObjectDetection.from_pretrained(str(weights), local_files_only=True)
    net = net.to(device).eval()

    def detect(image, phrases):
        # GroundingDINO reads lower-case phrases, each closed by a dot
        text = " . ".join(p.lower() for p in phrases) + " ."
        inputs = processor(images=image.numpy(), text=text, return_tensors="pt").to(device)
        with torch.no_grad():
            outputs = net(**inputs)
        # thresholds positionally: the box threshold's keyword is box_threshold in older
        # transformers and threshold in newer ones, at the same position
        result = processor.post_process_grounded_object_detection(
            outputs, inputs.input_ids, box_threshold, text_threshold,
            target_sizes=[tuple(image.shape[:2])])[0]
        return {"boxes": result["boxes"].cpu(), "scores": result["scores"].cpu(),
                "labels": result.get("text_labels", result["labels"])}

    return detect


def _load_sam(weights: Path, device: str) -> Callable:
    """The segmenter callable of ``GroundedSAMSegmentation`` from a local transformers snapshot."""
    from transformers import SamModel, SamProcessor

    processor = SamProcessor.from_pretrained(str(weights), local_files_only=True)
    net = SamModel.from_pretrained(str(weights), local_files_only=True).to(device).eval()

    def segment(image, boxes):
        inputs = processor(images=image.numpy(), input_boxes=[boxes.tolist()], return_tensors="pt")
        inputs = inputs.to(device)
        with torch.no_grad():
            outputs = net(**inputs, multimask_output=False)
        masks = processor.image_processor.post_process_masks(
            outputs.pred_masks.cpu(), inputs["original_sizes"].cpu(),
            inputs["reshaped_input_sizes"].cpu())[0]
        return {"masks": masks[:, 0]}

    return segment


# ------------------------------------------------------------------------------ matching


class LightGlueMatcher:
    """SuperPoint keypoints matched by LightGlue (cvg/LightGlue): how much two views share.

    What it feeds: the judge step (paper, Episode Finish) ranks the stored views by their matches
    with the goal image (``rank_views``), and the reasoning backend confirms the target on the best
    of them; the same counts (``match_counts``) tell whether a stage's frames overlap enough to
    give a multi-view geometry model constraints. It is not on the geometry path: odometry gives
    the poses.

    Model callables (the loader builds both from the lightglue package):
      extractor(image f32[3, h, w] in [0, 1]) -> {"keypoints": f32[1, n, 2], "descriptors":
        f32[1, n, d], ...}: ``SuperPoint.extract``.
      matcher({"image0": feats0, "image1": feats1}) -> {"matches": [i64[k, 2]], ...}:
        ``LightGlue.forward`` on one pair (a list of one index-pair array); checked in
        lightglue/lightglue.py's forward docstring and the README's usage.

    Args:
      extractor, matcher: the callables; loaded from ``weights_dir`` when None.
      weights_dir: a torch hub directory whose ``checkpoints/`` holds the released SuperPoint and
        LightGlue ``.pth`` files: lightglue fetches them through torch hub, which reads that cache
        instead of downloading.
      device: where loaded models run.
      max_keypoints: SuperPoint's keypoints per image.
    """

    name = "lightglue"

    def __init__(self, extractor: Callable | None = None, matcher: Callable | None = None, *,
                 weights_dir: str | Path | None = None, device: str = "cpu", max_keypoints: int = 1024):
        if extractor is None or matcher is None:
            _check_available("lightglue", "lightglue",
                             "pip install git+https://github.com/cvg/LightGlue",
                             {"weights_dir": weights_dir})
            cached = [p.name for p in (Path(weights_dir) / "checkpoints").glob("*.pth")]
            if not any("lightglue" in n for n in cached) or \
                    not any(n.startswith("superpoint") and "lightglue" not in n for n in cached):
                raise BackendUnavailable(
                    f"the lightglue backend cannot load: {weights_dir}/checkpoints needs SuperPoint's "
                    "and LightGlue's released .pth files (weights are never downloaded)")
            extractor, matcher = _load_lightglue(Path(weights_dir), device, max_keypoints)
        self.extractor = extractor
        self.matcher = matcher
        self.description = "SuperPoint + LightGlue" + (f" from {weights_dir}" if weights_dir else
                                                       " (injected models)")

    def _features(self, image: torch.Tensor) -> dict:
        return self.extractor(image.permute(2, 0, 1).float() / 255.0)

    def match_counts(self, query: torch.Tensor, views: torch.Tensor) -> torch.Tensor:
        """i64[N]: matches between ``query`` u8[h, w, 3] and each of ``views`` u8[N, h', w', 3]."""
        feats0 = self._features(query)
        counts = [len(self.matcher({"image0": feats0, "image1": self._features(v)})["matches"][0])
                  for v in views]
        return torch.tensor(counts, dtype=torch.int64)

    def rank_views(self, query: torch.Tensor, views: torch.Tensor, k: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` views (fewer if there are fewer) sharing most matches with ``query``:
        (indices i64[k], counts i64[k]), best first, ties to the earlier view."""
        counts = self.match_counts(query, views)
        order = sorted(range(len(counts)), key=lambda i: (-int(counts[i]), i))[:k]
        return torch.tensor(order, dtype=torch.int64), counts[order]


def _load_lightglue(weights_dir: Path, device: str, max_keypoints: int):
    """(extractor, matcher) callables of ``LightGlueMatcher``, their weights read from the torch
    hub cache at ``weights_dir``."""
    from lightglue import LightGlue, SuperPoint

    previous = torch.hub.get_dir()
    torch.hub.set_dir(str(weights_dir))
    try:
        extractor = SuperPoint(max_num_keypoints=max_keypoints).eval().to(device)
        matcher = LightGlue(features="superpoint").eval().to(device)
    finally:
        torch.hub.set_dir(previous)

    def extract(image):
        with torch.no_grad():
            return extractor.extract(image.to(device))

    def match(pair):
        with torch.no_grad():
            return matcher(pair)

    return extract, match
