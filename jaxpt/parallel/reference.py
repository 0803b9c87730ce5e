"""The multi-device partition on one device, as a reference: what an ``n_devices`` render of
:mod:`jaxpt.parallel.distributed` computes, pass by pass, device by device (see
docs/DISTRIBUTED.md for what is bit-identical to what)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..integrator.passes import compiler_options, pass_step_traced
from ..render import RenderSession
from .distributed import plan


def partitioned_reference(scene, *, spp: int, n_devices: int, spp_per_pass: int, key=0,
                          depth: int | None = None, filter: str = "box", nee: bool = True,
                          pool_size: int | None = None, variant: str = "regen"):
    """On one device, what an ``n_devices`` render computes: for every global pass, the
    devices' sub-passes one after another, their partial images added in device order, then
    added to the running sum. Returns (image, nonfinite, segments)."""
    s = RenderSession(scene, spp=spp, key=key, depth=depth, filter=filter, nee=nee,
                      pool_size=pool_size, variant=variant, spp_per_pass=spp_per_pass)
    total = jnp.zeros_like(s.device_sum())
    # compiled with the sessions' options, so that the arithmetic is theirs bit for bit
    step = pass_step_traced.lower(scene, total, np.uint32(s.seed), np.int32(0), np.int32(0),
                                  cfg=s.cfg).compile(compiler_options(jax.devices()[0].platform))
    nonfinite = segments = 0
    for entries in plan(spp, s.cfg.spp_per_pass, n_devices):
        acc = None
        for q, kv in entries:
            part, nf, seg = step(scene, jnp.zeros_like(total), np.uint32(s.seed), np.int32(q), np.int32(kv))
            acc = part if acc is None else acc + part
            nonfinite += int(nf)
            segments += int(seg)
        total = total + acc
    return np.asarray(total / spp, np.float32), nonfinite, segments
