"""Spread a leading batch axis (seeds, grid pairs, episodes) over ``jax.devices()``.

The same jitted code runs on 1 or 8 GPUs: arrays are placed with a ``NamedSharding`` over a 1-D
mesh and XLA partitions the computation (GSPMD); no hand-written collectives. Tested on CPU with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: all of ``jax.devices()``)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), (AXIS,))


def local_abstract(tree):
    """Shapes and dtypes of ``tree``'s leaves, placed on this process's first device: the
    target of a checkpoint restore. A checkpoint written on another machine (a GPU's, say)
    records that machine's devices, and orbax refuses to restore onto them elsewhere."""
    here = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=here), tree)


def padded_size(n: int, num_devices: int) -> int:
    """Smallest multiple of ``num_devices`` that is >= n."""
    return -(-n // num_devices) * num_devices


def pad_leading(tree, size: int):
    """Pad every leaf's leading axis to ``size`` by repeating its last row (results for the
    padding rows are to be dropped by the caller)."""
    def pad(x):
        n = x.shape[0]
        if n == size:
            return x
        reps = jnp.repeat(x[-1:], size - n, axis=0)
        return jnp.concatenate([x, reps], axis=0)
    return jax.tree.map(pad, tree)


def shard_leading(tree, mesh: Mesh | None = None):
    """Place every leaf with its leading axis split over the mesh (other axes replicated).

    The leading axis must be divisible by the number of devices (see ``pad_leading``).
    """
    mesh = batch_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size

    def put(x):
        if x.shape[0] % n_dev:
            raise ValueError(f"leading axis {x.shape[0]} is not divisible by {n_dev} devices; "
                             "pad it with pad_leading first")
        spec = P(AXIS, *([None] * (x.ndim - 1)))
        return jax.device_put(x, NamedSharding(mesh, spec))
    return jax.tree.map(put, tree)


def replicate(tree, mesh: Mesh | None = None):
    """Place every leaf fully replicated on the mesh (e.g. the dataset or shared params)."""
    mesh = batch_mesh() if mesh is None else mesh
    return jax.tree.map(lambda x: jax.device_put(x, NamedSharding(mesh, P())), tree)
