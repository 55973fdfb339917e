"""Perception backends: a geometry model (depth and cameras) and a segmentation model (instance
masks) behind two small interfaces, chosen by name.

Names (``make_backends``):
  geometry: "simulated" (the default in simulation), "oracle", "vggt", "depth_anything_3".
  segmentation: "simulated" (the default), "oracle", "grounded_sam".

"simulated" and "oracle" read the renderer's ground truth (``RenderedStage``, passed as
``observations``) and say so in their ``description``; the real models read ``frames.rgb`` and load
only when installed and given local weights (``BackendUnavailable`` otherwise). LightGlue
(``LightGlueMatcher``) is a matcher for the judge step, not one of these two roles.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Protocol, Sequence, runtime_checkable

from ..types import Detections, GeometryPrediction, StageFrames
from .adapters import (BackendUnavailable, DepthAnything3Geometry, GroundedSAMSegmentation,
                       LightGlueMatcher, VGGTGeometry)
from .simulated import (SIMILAR_CATEGORIES, RenderedStage, SimulatedGeometry,
                        SimulatedGeometryPrediction, SimulatedPerceptionConfig, SimulatedSegmentation)

__all__ = ["GeometryBackend", "SegmentationBackend", "GEOMETRY_BACKENDS", "SEGMENTATION_BACKENDS",
           "make_backends", "BackendUnavailable", "RenderedStage", "SimulatedPerceptionConfig",
           "SimulatedGeometry", "SimulatedGeometryPrediction", "SimulatedSegmentation",
           "SIMILAR_CATEGORIES", "VGGTGeometry", "DepthAnything3Geometry", "GroundedSAMSegmentation",
           "LightGlueMatcher"]


@runtime_checkable
class GeometryBackend(Protocol):
    """Depth and cameras for a stage, in the model's own frame (``GeometryPrediction``).

    Attributes:
      name: the registry name.
      description: what it is, for reports (a simulated backend says it is simulated).
    """

    name: str
    description: str

    def predict(self, frames: StageFrames, observations=None) -> GeometryPrediction:
        """``observations``: the renderer's ``RenderedStage`` (read by simulated backends only)."""
        ...


@runtime_checkable
class SegmentationBackend(Protocol):
    """Instance masks for a stage in the three groups (``Detections``).

    Attributes:
      name: the registry name.
      description: what it is, for reports.
    """

    name: str
    description: str

    def detect(self, frames: StageFrames, prompts: Sequence[Sequence[str]],
               observations=None) -> Detections:
        """``prompts``: per episode, the target and sub-target category names."""
        ...


def _simulated(kind):
    def make(**options):
        fields = {f.name for f in dataclasses.fields(SimulatedPerceptionConfig)}
        if set(options) - fields:
            raise ValueError(f"unknown options {sorted(set(options) - fields)} for the simulated "
                             f"backend; SimulatedPerceptionConfig's fields are "
                             f"{', '.join(sorted(fields))}")
        return kind(SimulatedPerceptionConfig(**options))
    return make


def _oracle(kind):
    def make():
        return kind(SimulatedPerceptionConfig.oracle(), name="oracle")
    return make


GEOMETRY_BACKENDS = {
    "simulated": _simulated(SimulatedGeometry),
    "oracle": _oracle(SimulatedGeometry),
    "vggt": VGGTGeometry,
    "depth_anything_3": DepthAnything3Geometry,
}
SEGMENTATION_BACKENDS = {
    "simulated": _simulated(SimulatedSegmentation),
    "oracle": _oracle(SimulatedSegmentation),
    "grounded_sam": GroundedSAMSegmentation,
}


def _make(role: str, registry: dict, spec):
    """Build the backend ``spec`` names: a name, or a dict with "name" and the backend's options."""
    options = dict(spec) if isinstance(spec, dict) else {"name": spec}
    name = options.pop("name", "simulated")
    if name not in registry:
        other = SEGMENTATION_BACKENDS if registry is GEOMETRY_BACKENDS else GEOMETRY_BACKENDS
        hint = f" ({name!r} is a {'segmentation' if role == 'geometry' else 'geometry'} backend)" \
            if name in other else ""
        raise ValueError(f"unknown {role} backend {name!r}{hint}; known: {', '.join(registry)}")
    factory = registry[name]
    try:
        inspect.signature(factory).bind(**options)
    except TypeError as e:
        raise ValueError(f"bad options for the {role} backend {name!r}: {e}") from None
    return factory(**options)


def make_backends(config: dict | None = None) -> tuple[GeometryBackend, SegmentationBackend]:
    """The (geometry, segmentation) backends a config names.

    Args:
      config: ``{"geometry": spec, "segmentation": spec}``, each spec a backend name or a dict
        ``{"name": ..., **options}`` (the simulated backend's options are
        ``SimulatedPerceptionConfig``'s fields, the real ones' their constructor's keywords, e.g.
        ``{"name": "vggt", "weights": "/models/VGGT-1B"}``); a missing spec is "simulated".

    Raises:
      ValueError: an unknown backend name (named, with the known ones) or option.
      BackendUnavailable: a real model's package or local weights are missing.
    """
    config = config or {}
    unknown = set(config) - {"geometry", "segmentation"}
    if unknown:
        raise ValueError(f"unknown perception config keys {sorted(unknown)}; "
                         "known: geometry, segmentation")
    return (_make("geometry", GEOMETRY_BACKENDS, config.get("geometry", "simulated")),
            _make("segmentation", SEGMENTATION_BACKENDS, config.get("segmentation", "simulated")))
