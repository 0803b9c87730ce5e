"""The pass program: one pass of the integrator traced and resolved into the film's running
sum, jitted (``pass_step``, its input sum donated; ``pass_step_traced`` for use inside other
traced code), the XLA options it is compiled with, and the per-device defaults of its size.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from functools import partial

import jax
import jax.numpy as jnp

from ..kernels.camera import exact_film_positions
from ..kernels.film import resolve
from ..scene import Scene
from .wavefront import PassConfig, camera_uniforms, cell_sample_index, run_pass


def device_kind() -> str:
    """'cpu' or the accelerator's name."""
    d = jax.devices()[0]
    return "cpu" if d.platform == "cpu" else getattr(d, "device_kind", d.platform)


@functools.lru_cache(maxsize=None)
def _cpu_has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " avx512f" in line for line in f)
    except OSError:
        return False


def compiler_options(platform: str) -> dict | None:
    """XLA options for the pass program on ``platform``. On a CPU with AVX-512: 512-bit vectors
    (LLVM's default prefers 256; the pass measured 8-10% more samples/s on the 2-core test
    machine's Xeon: docs/PERF.md). Nothing when ``XLA_FLAGS`` sets the width."""
    if platform != "cpu" or "xla_cpu_prefer_vector_width" in os.environ.get("XLA_FLAGS", ""):
        return None
    return {"xla_cpu_prefer_vector_width": 512} if _cpu_has_avx512() else None


def default_pool_size() -> int:
    """Lanes in the path pool: 8192 on a CPU (the pool's state stays in cache: 4096-8192 was
    fastest on the 2-core test machine, 2x faster than 65536; docs/PERF.md), 1M on an
    accelerator."""
    return 1 << 13 if device_kind() == "cpu" else 1 << 20


def default_spp_per_pass(n_cells: int, spp: int) -> int:
    """Samples per cell per pass: enough that a pass is many pools long, so the pass's tail
    (lanes idle while the last paths finish) is short: 32 pools on a CPU (at 200x200, 7 spp
    per pass instead of 1; 4-16 spp per pass measured 10-20% faster than 1: docs/PERF.md),
    4 on an accelerator."""
    target = (32 if device_kind() == "cpu" else 4) * default_pool_size()
    return int(max(1, min(spp, 256, math.ceil(target / n_cells))))


def pass_body(scene: Scene, total, seed, pass_index, k_valid, cfg: PassConfig):
    """One pass traced and resolved into the running sum ``total`` (H, W, 3)."""
    total, nonfinite, segments, _ = pass_body_and_buffer(scene, total, seed, pass_index, k_valid, cfg)
    return total, nonfinite, segments


def pass_body_and_buffer(scene: Scene, total, seed, pass_index, k_valid, cfg: PassConfig):
    """``pass_body`` and the pass's sample radiances, (k, cells_h, cells_w, 3), as the film
    resolves them (a sample dropped by the film guard is NaN there with ``cfg.dropped == "nan"``,
    and 0 in the sum)."""
    lay = cfg.layout
    seed = jnp.asarray(seed, jnp.uint32)
    sid = jnp.arange(cfg.spp_per_pass * lay.n_cells, dtype=jnp.int32)
    cell, s = cell_sample_index(cfg, sid, pass_index)
    dt = scene.camera.eye.dtype
    jit, u_lens = jax.vmap(lambda c, ss: camera_uniforms(seed, c, ss, cfg.rng))(cell, s)
    jit, u_lens = jit.astype(dt), u_lens.astype(dt)
    weight = None
    ray_scene = scene
    if cfg.gradient == "exact":
        # Rays see the camera with focus and field of view detached; the film positions carry
        # their whole dependence (camera.exact_film_positions).
        cam = scene.camera
        ray_cam = dataclasses.replace(cam, focus_distance=jax.lax.stop_gradient(cam.focus_distance),
                                      fovy=jax.lax.stop_gradient(cam.fovy))
        ray_scene = dataclasses.replace(scene, camera=ray_cam)
        jit, weight = jax.vmap(lambda c, j, u: exact_film_positions(
            cam, lay, c, j, u, scene.features.thin_lens))(cell, jit, u_lens)
        weight = weight.reshape(cfg.spp_per_pass, lay.cells_h, lay.cells_w)
    buf, nonfinite, segments = run_pass(ray_scene, cfg, seed, pass_index, k_valid)
    if weight is not None:
        buf = buf * weight[..., None]
    jit = jit.reshape(cfg.spp_per_pass, lay.cells_h, lay.cells_w, 2)
    kept = jnp.where(jnp.isfinite(buf), buf, 0.0) if cfg.dropped == "nan" else buf
    return total + resolve(lay, kept, jit, k_valid), nonfinite, segments, buf


pass_step = partial(jax.jit, static_argnames=("cfg",), donate_argnums=(1,))(pass_body)
pass_step_traced = partial(jax.jit, static_argnames=("cfg",))(pass_body)
pass_and_buffer_traced = partial(jax.jit, static_argnames=("cfg",))(pass_body_and_buffer)
