"""The evaluation protocol: every number that makes two ObjectNav results comparable, in one place.

Papers differ silently in these (success distance, turn angle, step limit); every report names its
protocol by printing this dataclass. Presets:

- ``habitat``: habitat-lab's ObjectNav task (``objectnav_hm3d.yaml``): success within 0.1 m of a
  view point, view points within 1.0 m of the object, 0.25 m steps, 30 degree turns, 500 steps,
  agent radius 0.18 m and camera at 0.88 m.
- ``mvpnav_release``: the MVP-Nav authors' public release: success within 1.0 m, 10 degree turns,
  otherwise as ``habitat``.
"""

from __future__ import annotations

import dataclasses

from eval.world.sim import CameraConfig, SimConfig

__all__ = ["Protocol", "PRESETS", "protocol"]


@dataclasses.dataclass(frozen=True)
class Protocol:
    """ObjectNav protocol settings (metres, degrees, steps)."""

    name: str = "habitat"
    success_distance: float = 0.1
    view_point_radius: float = 1.0
    forward_step: float = 0.25
    turn_angle_deg: float = 30.0
    max_steps: int = 500
    agent_radius: float = 0.18
    camera_height: float = 0.88
    min_geodesic: float = 1.0
    max_geodesic: float = 30.0

    def sim_config(self) -> SimConfig:
        """The simulator's action geometry and step limit under this protocol."""
        return SimConfig(self.forward_step, self.turn_angle_deg, self.max_steps)

    def camera(self) -> CameraConfig:
        """The default camera, at this protocol's height."""
        return CameraConfig(camera_height=self.camera_height)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    "habitat": Protocol(),
    "mvpnav_release": Protocol(name="mvpnav_release", success_distance=1.0, turn_angle_deg=10.0),
}


def protocol(name: str = "habitat", **overrides) -> Protocol:
    """A preset, optionally with fields replaced.

    Raises:
      KeyError: an unknown preset; TypeError: an unknown field (both named).
    """
    if name not in PRESETS:
        raise KeyError(f"unknown protocol {name!r}; presets are {', '.join(PRESETS)}")
    bad = set(overrides) - {f.name for f in dataclasses.fields(Protocol)}
    if bad:
        raise TypeError(f"unknown protocol field(s) {', '.join(sorted(bad))}")
    return dataclasses.replace(PRESETS[name], **overrides)
