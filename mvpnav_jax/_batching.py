"""Running a single-episode kernel over a batch with the strategy that is fastest on the backend.

Measured on the project's 2-core CPU (DESIGN.md): ``vmap`` over a batch of Eikonal solves is 2 to 4
times slower per map than one map at a time, because the batched ``while_loop`` runs until the
slowest map converges and the wider arrays fall out of cache; spreading a sequential ``lax.map``
over the host's devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``) with ``shard_map``
was fastest. On GPU and TPU ``vmap`` wins. The strategies give the same results.
"""
from __future__ import annotations

import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

STRATEGIES = ("auto", "vmap", "map", "sharded_map")


def configure_host_devices(count: int | None = None) -> None:
    """Ask XLA for ``count`` CPU devices (default: one per core) so ``sharded_map`` can use them.

    Must run before JAX initialises its backends (before the first array is made); afterwards it
    raises ``RuntimeError``. Leaves an explicit ``--xla_force_host_platform_device_count`` alone.
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError("configure_host_devices must be called before JAX creates any array")
    count = count or os.cpu_count() or 1
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def resolve_strategy(strategy: str = "auto") -> str:
    """The concrete strategy ``auto`` stands for on the default backend."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown batching strategy {strategy!r}; choose from {STRATEGIES}")
    if strategy != "auto":
        return strategy
    if jax.default_backend() != "cpu":
        return "vmap"
    return "sharded_map" if jax.local_device_count() > 1 else "map"


def _pad_batch(args, size: int, multiple: int):
    """``args`` with the last episode repeated until the batch ``size`` is a multiple of ``multiple``."""
    pad = (-size) % multiple

    def pad_leaf(x):
        if pad == 0:
            return x
        return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad_leaf, args)


def batched(fn: Callable, strategy: str = "auto") -> Callable:
    """``fn`` mapped over the leading axis of every leaf of its positional arguments.

    Args:
      fn: a single-episode function of pytrees of arrays. Close over static and shared arguments
        (``functools.partial``); every positional argument must carry the batch axis ``B``.
      strategy: ``"vmap"``, ``"map"`` (sequential ``lax.map``), ``"sharded_map"`` (``lax.map`` on
        each of the local devices' shares of the batch) or ``"auto"`` (:func:`resolve_strategy`).

    Returns:
      A function of the batched arguments returning ``fn``'s outputs stacked along ``B``; it may be
      jitted.
    """
    strategy = resolve_strategy(strategy)

    def apply_map(*args):
        return jax.lax.map(lambda a: fn(*a), args)

    if strategy == "vmap":
        return jax.vmap(fn)
    if strategy == "map":
        return apply_map

    def apply_sharded(*args):
        size = jax.tree_util.tree_leaves(args)[0].shape[0]
        # A batch smaller than the device count uses that many devices: padding would be wasted work.
        devices = np.array(jax.local_devices()[:size])
        if devices.size == 1:
            return apply_map(*args)
        padded = _pad_batch(args, size, devices.size)
        mesh = Mesh(devices, ("batch",))
        spec = PartitionSpec("batch")
        # check_vma=False: kernels written for one episode build loop carries from constants.
        out = jax.shard_map(
            apply_map, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False
        )(*padded)
        return jax.tree_util.tree_map(lambda x: x[:size], out)

    return apply_sharded
