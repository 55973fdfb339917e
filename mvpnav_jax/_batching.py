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


def _batch_devices(size: int) -> np.ndarray:
    """The devices ``sharded_map`` spreads a batch of ``size`` over: a batch smaller than the device
    count uses that many devices (padding would be wasted work)."""
    return np.array(jax.local_devices()[:max(size, 1)])


def _check_in_axes(in_axes, nargs: int) -> tuple:
    in_axes = (0,) * nargs if in_axes == 0 else tuple(in_axes)
    if len(in_axes) != nargs or any(a not in (0, None) for a in in_axes):
        raise ValueError(f"batched: in_axes must give 0 or None for each of the {nargs} "
                         f"positional arguments, got {in_axes}")
    if 0 not in in_axes:
        raise ValueError("batched: at least one argument must carry the batch axis (in_axes 0)")
    return in_axes


def replicate(tree, batch_size: int, strategy: str = "auto"):
    """``tree``'s arrays placed where :func:`batched` reads a shared (``in_axes=None``) argument
    for a batch of ``batch_size``: on every device ``sharded_map`` uses, so a call copies nothing;
    on one device otherwise. Update such arrays with jitted functions (they keep the placement)."""
    strategy = resolve_strategy(strategy)
    devices = _batch_devices(batch_size)
    if strategy != "sharded_map" or devices.size == 1:
        return jax.device_put(tree, jax.local_devices()[0])
    sharding = jax.sharding.NamedSharding(Mesh(devices, ("batch",)), PartitionSpec())
    return jax.device_put(tree, sharding)


def batched(fn: Callable, strategy: str = "auto", in_axes=0) -> Callable:
    """``fn`` mapped over the leading axis of its batched positional arguments.

    Args:
      fn: a single-episode function of pytrees of arrays. Arrays every episode shares (a pool of
        scenes, a parameter set) are arguments with ``in_axes`` None, never values ``fn`` closes
        over: JAX would bake closed-over arrays into the compiled program as constants. Close over
        static values only (``functools.partial``).
      strategy: ``"vmap"``, ``"map"`` (sequential ``lax.map``), ``"sharded_map"`` (``lax.map`` on
        each of the local devices' shares of the batch) or ``"auto"`` (:func:`resolve_strategy`).
      in_axes: 0 (every argument carries the batch axis ``B``) or a tuple with 0 or None per
        positional argument (None: shared by the batch, passed whole to every episode; place it
        with :func:`replicate` so that ``sharded_map`` copies nothing per call).

    Returns:
      A function of the arguments returning ``fn``'s outputs stacked along ``B``; it may be
      jitted.
    """
    strategy = resolve_strategy(strategy)

    def split(args):
        axes = _check_in_axes(in_axes, len(args))
        mapped = tuple(a for a, ax in zip(args, axes) if ax == 0)
        shared = tuple(a for a, ax in zip(args, axes) if ax is None)

        def join(m, s):
            m, s = iter(m), iter(s)
            return tuple(next(m) if ax == 0 else next(s) for ax in axes)

        return mapped, shared, join

    def apply_map(*args):
        mapped, shared, join = split(args)
        return jax.lax.map(lambda a: fn(*join(a, shared)), mapped)

    if strategy == "vmap":
        return lambda *args: jax.vmap(fn, in_axes=_check_in_axes(in_axes, len(args)))(*args)
    if strategy == "map":
        return apply_map

    def apply_sharded(*args):
        mapped, shared, join = split(args)
        size = jax.tree_util.tree_leaves(mapped)[0].shape[0]
        devices = _batch_devices(size)
        if devices.size == 1:
            return apply_map(*args)
        padded = _pad_batch(mapped, size, devices.size)
        mesh = Mesh(devices, ("batch",))
        inner = lambda m, s: jax.lax.map(lambda a: fn(*join(a, s)), m)  # noqa: E731
        # check_vma=False: kernels written for one episode build loop carries from constants.
        out = jax.shard_map(
            inner, mesh=mesh, in_specs=(PartitionSpec("batch"), PartitionSpec()),
            out_specs=PartitionSpec("batch"), check_vma=False
        )(padded, shared)
        return jax.tree_util.tree_map(lambda x: x[:size], out)

    return apply_sharded
