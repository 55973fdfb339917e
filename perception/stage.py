"""The stage buffer: the frames each episode gathers until its stage is processed, at most
``MAX_STAGE_FRAMES`` (the paper: about 30 images per stage; more than 50 risks running out of
memory in the global reconstruction), all episodes' frames processed together.

Legend as in ``perception.types``; ``...`` a frame tensor's own dimensions.
"""

from __future__ import annotations

import torch

from .types import MAX_STAGE_FRAMES, StageFrames

__all__ = ["StageBuffer"]


class StageBuffer:
    """Up to ``capacity`` frames per episode for B episodes.

    Frames are written into preallocated [B, capacity, ...] tensors (made at the first ``add``,
    with the dtypes and shapes given then); each episode keeps its own count.

    Args:
      camera_height: f32[B] (or a float for all), the camera's height above the floor, metres.
      batch_size: B, needed when ``camera_height`` is a float.
      capacity: frames per episode, at most ``MAX_STAGE_FRAMES``.

    Raises:
      ValueError: ``capacity`` outside 1..MAX_STAGE_FRAMES.
    """

    def __init__(self, camera_height, batch_size: int | None = None,
                 capacity: int = MAX_STAGE_FRAMES):
        if not 1 <= capacity <= MAX_STAGE_FRAMES:
            raise ValueError(f"StageBuffer capacity must be 1..{MAX_STAGE_FRAMES}, got {capacity}")
        height = torch.as_tensor(camera_height, dtype=torch.float32)
        B = int(batch_size) if batch_size is not None else int(height.numel())
        self.camera_height = height.expand(B).clone() if height.ndim == 0 else height.reshape(B)
        self.capacity = capacity
        self.count = torch.zeros(B, dtype=torch.int64)
        self._data: dict[str, torch.Tensor] = {}

    @property
    def batch_size(self) -> int:
        return int(self.count.shape[0])

    @property
    def full(self) -> torch.Tensor:
        """bool[B]: episodes holding ``capacity`` frames (their stage must be taken)."""
        return self.count >= self.capacity

    def add(self, rgb: torch.Tensor, cam_to_world: torch.Tensor, active: torch.Tensor | None = None,
            **observations: torch.Tensor) -> None:
        """Append one frame to each active episode.

        Args:
          rgb: u8[B, h, w, 3].
          cam_to_world: f32[B, 4, 4], odometry camera poses (world frame).
          active: bool[B], which episodes take this frame (None: all).
          observations: further per-frame tensors [B, ...] (depth, masks, ...), kept alongside;
            the same names at every ``add`` until the buffer is taken or reset.

        Raises:
          ValueError: an active episode already holds ``capacity`` frames (take its stage first),
            or the names or shapes differ from earlier frames.
        """
        frame = {"rgb": rgb, "cam_to_world": cam_to_world, **observations}
        active = torch.ones(self.batch_size, dtype=torch.bool) if active is None \
            else torch.as_tensor(active, dtype=torch.bool)
        over = active & self.full
        if over.any():
            episodes = over.nonzero().flatten().tolist()
            raise ValueError(f"stage buffer full: episodes {episodes} already hold {self.capacity} "
                             f"frames (at most {MAX_STAGE_FRAMES} per stage); take() the stage "
                             "before adding more")
        if not self._data:
            self._data = {k: torch.zeros((self.batch_size, self.capacity) + tuple(v.shape[1:]),
                                         dtype=v.dtype, device=v.device) for k, v in frame.items()}
        if frame.keys() != self._data.keys():
            raise ValueError(f"frame fields {sorted(frame)} differ from the stage's "
                             f"{sorted(self._data)}")
        b = active.nonzero().flatten()
        slot = self.count[b]
        b_np, slot_np = b.numpy(), slot.numpy()
        for k, v in frame.items():
            if v.shape[1:] != self._data[k].shape[2:]:
                raise ValueError(f"frame field {k!r} has shape {tuple(v.shape)}, the stage holds "
                                 f"{tuple(self._data[k].shape[2:])} per episode")
            if v.device.type == "cpu" and self._data[k].device.type == "cpu":
                # numpy's indexed copy, one thread: torch's copies of these small frames wake
                # its thread pool each time, several times slower between the JAX steps
                self._data[k].numpy()[b_np, slot_np] = v.numpy()[b_np]
            else:
                self._data[k][b, slot] = v[b].to(self._data[k])
        self.count[b] += 1

    def latest(self, episode: int, name: str, n: int) -> torch.Tensor:
        """The last ``min(n, count)`` frames of field ``name`` ("rgb", "cam_to_world" or an
        added observation) of one episode, oldest first: [k, ...]; nothing is dropped.

        Raises:
          KeyError: no field ``name`` (or nothing added since the last reset).
        """
        if name not in self._data:
            raise KeyError(f"the stage buffer holds no field {name!r}; it holds "
                           f"{sorted(self._data)}")
        count = int(self.count[episode])
        return self._data[name][episode, max(count - n, 0):count]

    def take(self, episodes: torch.Tensor | None = None
             ) -> tuple[StageFrames, dict[str, torch.Tensor]]:
        """The stage so far of ``episodes`` bool[B] (None: all), whose frames are then dropped.

        Returns:
          (frames, observations): ``StageFrames`` of the E taken episodes (in batch order) with
          T = the most frames any of them holds (``valid`` marks each episode's own; missing frames
          are zeros), and the other added fields as [E, T, ...] tensors. For one episode they
          are views of the buffer (no copy): read them before the next ``add``, which reuses
          its frames.

        Raises:
          ValueError: nothing was added since the last take or reset, or no episode is taken.
        """
        if not self._data:
            raise ValueError("the stage buffer holds no frames")
        rows = (torch.arange(self.batch_size) if episodes is None
                else torch.as_tensor(episodes, dtype=torch.bool).nonzero().flatten())
        if rows.numel() == 0:
            raise ValueError("take: no episode selected")
        count = self.count[rows]
        T = max(int(count.max()), 1)
        if rows.numel() == 1:
            r = int(rows[0])
            data = {k: v[r:r + 1, :T] for k, v in self._data.items()}
        else:
            data = {k: v[rows, :T] for k, v in self._data.items()}
        device = data["rgb"].device
        valid = (torch.arange(T)[None, :] < count[:, None]).to(device)
        frames = StageFrames(rgb=data.pop("rgb"), cam_to_world=data.pop("cam_to_world"),
                             valid=valid, camera_height=self.camera_height[rows].to(device))
        if episodes is None:
            self.reset()
        else:
            self.count[rows] = 0
        return frames, data

    def reset(self, episodes: torch.Tensor | None = None) -> None:
        """Drop the frames of ``episodes`` bool[B] (None: all, and forget the fields' shapes)."""
        if episodes is None:
            self.count.zero_()
            self._data = {}
        else:
            self.count[torch.as_tensor(episodes, dtype=torch.bool)] = 0
