"""The public rendering entry points: ``render`` and the progressive ``RenderSession``.

One jitted function traces a pass (``integrator.passes.pass_step``) and resolves it into the
running sum; a pass holds ``spp_per_pass`` samples per film cell. Passes are accumulated in order,
so the image depends on (scene, seed, spp, spp_per_pass) only, never on the pool size.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .kernels import sampling
from . import options
from .kernels.film import FilmLayout
from .metrics import PassNoise
from .scene import Scene
from .kernels.vecmath import round_up
from .integrator.passes import (compiler_options, default_pool_size, default_spp_per_pass,
                                pass_and_buffer_traced, pass_step, pass_step_traced)
from .integrator.wavefront import PassConfig
from .options import DEFAULT_RNG


# Pool sizes are rounded up to a multiple of this many lanes. On a CPU every loop over the pool's
# lanes then runs whole vectors (16 float32 lanes at 512 bits) with no scalar remainder, whose
# code may round differently (one ulp apart on an AMD EPYC with AVX-512 and 512-bit vectors:
# docs/PERF.md), so a sample's radiance does not depend on its lane.
LANE_BLOCK = 32

# Passes before a session's noise estimate (RenderSession(noise=True)) is reported: with fewer,
# the per-pixel variances rest on too few batches, and a target can be met by early luck
# (paths to a small bright light not yet drawn).
NOISE_MIN_PASSES = 8
# With noise=True and no spp_per_pass, a pass holds at most spp / NOISE_PASSES samples per
# pixel, and at most NOISE_MAX_SPP_PER_PASS: small images would otherwise render their spp in a
# handful of long passes, and a target could be reached only after NOISE_MIN_PASSES of them.
NOISE_PASSES = 32
NOISE_MAX_SPP_PER_PASS = 16


def seed_from_key(key) -> int:
    """A uint32 seed from an int or a JAX PRNG key."""
    if isinstance(key, (int, np.integer)):
        return int(key) & 0xFFFFFFFF
    data = np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                      else key).astype(np.uint64).ravel()
    h = 0x811C9DC5
    for w in data:
        h = ((h ^ int(w)) * 0x01000193) & 0xFFFFFFFF
    return h


# The leaves of a Scene that derivatives are taken with respect to: material, medium and camera
# lens values (jaxpt.params names them). Sampling probabilities and geometry are not among them.
DIFFERENTIABLE_LEAVES = (
    ".materials.rgb", ".materials.specex", ".materials.specrgb", ".materials.w_diffuse",
    ".materials.w_mirror", ".materials.w_glass", ".materials.ior", ".materials.emittance",
    ".materials.refl", ".materials.refr", ".media.sigma_a", ".media.sigma_s",
    ".camera.focus_distance", ".camera.fovy", ".camera.aperture")
# Derivative columns traced together (one forward-mode pass carries this many tangents).
TANGENT_CHUNK = 8
# The step of the central difference that gives an IOR's exact derivative (gradient="exact"):
# its bias is of order IOR_STEP^2, its noise grows as 1 / IOR_STEP where the glass shows edges.
IOR_STEP = 5e-2


def _is_traced(tree) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _passes(cfg: PassConfig, spp: int):
    """(pass index, samples per cell it draws) of every pass of ``spp`` samples."""
    for pi in range(math.ceil(spp / cfg.spp_per_pass)):
        yield pi, min(cfg.spp_per_pass, spp - pi * cfg.spp_per_pass)


def _render_passes(scene: Scene, cfg: PassConfig, seed, spp: int, keep_buffers: bool = False):
    """The image as a traced value: every pass of ``spp`` samples traced in order (``seed``: a
    uint32, possibly traced). Each pass starts from a zero sum and is added here (the same
    sums, bit for bit), so that under ``jax.jvp`` every pass is one program: a running sum
    with a tangent would make the passes after the first another. ``keep_buffers``: also
    every pass's sample radiances, as (image, buffers) (``cfg.dropped == "nan"``: the samples
    the film guard dropped are NaN)."""
    cam = scene.camera
    zero = jnp.zeros((cam.height, cam.width, 3), cam.eye.dtype)
    step = pass_and_buffer_traced if keep_buffers else pass_step_traced
    total, buffers = zero, []
    for pi, kv in _passes(cfg, spp):
        part, _, _, *buf = step(scene, zero, seed, np.int32(pi), np.int32(kv), cfg=cfg)
        total = part if pi == 0 else total + part
        buffers += buf
    return (total / spp, tuple(buffers)) if keep_buffers else total / spp


def _buffer_bytes(scene: Scene, cfg: PassConfig, spp: int) -> int:
    """Bytes of every pass's sample radiances."""
    n_passes = math.ceil(spp / cfg.spp_per_pass)
    return n_passes * cfg.spp_per_pass * cfg.layout.n_cells * 3 * jnp.dtype(scene.camera.eye.dtype).itemsize


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _render_ad(cfg: PassConfig, spp: int, method: str, seed, scene: Scene):
    """``_render_passes`` with the derivative rule below: forward and reverse mode alike."""
    return _render_passes(scene, cfg, seed, spp)


def _perturbed(scene: Scene, d_scene):
    """[(name, primal leaf, tangent leaf)] of the leaves being differentiated."""
    from jax.custom_derivatives import SymbolicZero

    leaves = jax.tree_util.tree_flatten_with_path(scene)[0]
    tangents = jax.tree_util.tree_leaves(d_scene, is_leaf=lambda x: isinstance(x, SymbolicZero))
    out = []
    for (path, x), t in zip(leaves, tangents, strict=True):
        if isinstance(t, SymbolicZero) or not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            continue
        name = jax.tree_util.keystr(path)
        if name not in DIFFERENTIABLE_LEAVES:
            raise ValueError(
                f"jaxpt differentiates material, medium and camera lens values (jaxpt.parameters); "
                f"the derivative with respect to scene{name} is not implemented (moving geometry "
                f"changes silhouettes, which needs a reparametrisation jaxpt does not have)")
        out.append((name, x, t))
    return out


def _split_off(moved, name: str):
    """(the entry of leaf ``name`` in ``moved``, the others)."""
    (entry,) = [m for m in moved if m[0] == name]
    return entry, [m for m in moved if m[0] != name]


def _render_ad_jvp(cfg, spp, method, primals, tangents):
    """The image and its derivative along the tangents, in three parts: the values path replay
    covers, as one linear map (forward: one directional derivative; reverse: path replay); an
    IOR (gradient="exact"), by central differences; the rest (the camera; an IOR with
    gradient="naive"), by forward-mode columns, one per perturbed scalar. Columns and
    differences depend on the primal values only, so under reverse mode they are computed in
    the forward sweep and the backward sweep is one contraction, and jax.grad equals jax.jvp
    on the same key."""
    (seed, scene), (_, d_scene) = primals, tangents
    moved = _perturbed(scene, d_scene)
    if not moved:
        out = _render_passes(scene, cfg, seed, spp)
        return out, jnp.zeros_like(out)
    names = {n for n, _, _ in moved}
    camera_moved = bool(names & {".camera.focus_distance", ".camera.fovy"})
    if camera_moved and method == "exact" and cfg.layout.filter == "box":
        raise ValueError(
            "the exact derivative with respect to focus_distance or fovy does not exist with the box "
            "filter (its weights are discontinuous): use filter='tent' or filter='gaussian', or "
            "gradient='naive' for the per-ray derivative")
    cfg_d = dataclasses.replace(cfg, gradient="exact" if camera_moved and method == "exact" else "none")
    dt = scene.camera.eye.dtype
    # The exact aperture derivative is a boundary term: for a lens of radius a, the image is
    # the mean over the lens disk of L(p), so dI/da = 2/a (mean over the rim - mean over the
    # disk). The rim mean is a second render with the same keys, lens points on the rim.
    rim, t_a = None, None
    if method == "exact" and ".camera.aperture" in names:
        (_, _, t_a), moved = _split_off(moved, ".camera.aperture")
        if scene.features.thin_lens:  # (a pinhole's image is even in a: its derivative is 0)
            rim = _render_passes(scene, dataclasses.replace(cfg, lens="rim"), seed, spp)
    # An IOR moves the rays that pass the glass, and with them the edges the glass shows: the
    # exact derivative is a central difference on the same key, which includes their motion
    # (the per-ray derivative, gradient="naive", misses it).
    ior = None
    if method == "exact" and ".materials.ior" in names:
        ior, moved = _split_off(moved, ".materials.ior")
    # Values that weight paths without moving them: forward mode by one directional derivative,
    # reverse mode by path replay (jaxpt.integrator.replay), whatever their number. The rest
    # (the camera; an IOR with gradient="naive"): columns.
    from .integrator import replay

    local = [m for m in moved if m[0] in replay.LOCAL_LEAVES]
    moved = [m for m in moved if m[0] not in replay.LOCAL_LEAVES]
    buffers = None
    if moved:
        out, t_out = _columns(scene, moved, cfg_d, seed, spp)
    elif local and cfg.loop == "while" and _buffer_bytes(scene, cfg, spp) <= replay.BUFFER_BYTES:
        # The image's own sample radiances, for path replay to start from (keys follow
        # samples, so every lane-order variant gives the replay's paths).
        out, buffers = _render_passes(scene, dataclasses.replace(cfg, dropped="nan"), seed, spp,
                                      keep_buffers=True)
        t_out = 0.0
    else:
        out, t_out = _render_passes(scene, cfg, seed, spp), 0.0
    if local:
        t_out = t_out + _local_tangent(scene, local, dataclasses.replace(cfg, gradient="none"), seed, spp,
                                       buffers)
    if rim is not None:
        t_out = t_out + (2.0 / scene.camera.aperture) * (rim - out) * jnp.asarray(t_a, dt)
    if ior is not None:
        t_out = t_out + _ior_difference(scene, ior, dataclasses.replace(cfg, gradient="none"), seed, spp)
    return out, jnp.zeros_like(out) + t_out


def _ior_difference(scene: Scene, ior, cfg: PassConfig, seed, spp: int):
    """The image's derivative along an IOR tangent by central differences on the same key, one
    column per refractive material ((I(ior + h e_i) - I(ior - h e_i)) / 2h, h = IOR_STEP),
    contracted with the tangent. The columns depend on the primal values only, so reverse mode
    contracts the same columns (jax.grad equals jax.jvp on the same key). A material whose
    glass weight is 0 never refracts: its column is 0 and is not rendered (where the weights
    are traced, every material takes one)."""
    from .integrator.replay import with_leaves

    name, x, t = ior
    w_glass = scene.materials.w_glass
    if _is_traced(w_glass):
        ids = range(int(x.shape[0]))
    else:
        ids = np.flatnonzero(np.asarray(w_glass) > 0)
    dt = scene.camera.eye.dtype
    t_out = 0.0
    for i in ids:
        step = jnp.zeros(x.shape, x.dtype).at[i].set(IOR_STEP)
        up = _render_passes(with_leaves(scene, (name,), (x + step,)), cfg, seed, spp)
        down = _render_passes(with_leaves(scene, (name,), (x - step,)), cfg, seed, spp)
        t_out = t_out + (up - down) * (jnp.asarray(t, dt)[i] / (2.0 * IOR_STEP))
    return t_out


def _columns(scene: Scene, moved, cfg: PassConfig, seed: int, spp: int):
    """(image, its derivative along the tangents of ``moved``) by forward mode: one column per
    perturbed scalar, in chunks of equal width traced as one vmapped pass."""
    dt = scene.camera.eye.dtype
    flat = [jnp.ravel(x).astype(dt) for _, x, _ in moved]
    sizes = [f.shape[0] for f in flat]
    x0 = jnp.concatenate(flat)
    x_dot = jnp.concatenate([jnp.ravel(t).astype(dt) for _, _, t in moved])
    from .integrator.replay import with_leaves

    names = tuple(n for n, _, _ in moved)

    def image(x):
        parts = jnp.split(x, np.cumsum(sizes)[:-1])
        values = tuple(p.reshape(jnp.shape(v)).astype(v.dtype)
                       for p, (_, v, _) in zip(parts, moved, strict=True))
        return _render_passes(with_leaves(scene, names, values), cfg, seed, spp)

    n = x0.shape[0]
    if n == 1:  # one column: a plain jvp (a vmapped pass of width 1 compiles twice as long)
        out, col = jax.jvp(image, (x0,), (jnp.ones_like(x0),))
        return out, col * x_dot[0]
    # Chunks of equal width (one compiled program), the last padded with zero columns.
    n_chunks = -(-n // TANGENT_CHUNK)
    width = -(-n // n_chunks)
    basis = jnp.eye(n_chunks * width, n, dtype=dt)
    x_dot = jnp.concatenate([x_dot, jnp.zeros((n_chunks * width - n,), dt)])
    out, t_out = None, None
    for lo in range(0, n_chunks * width, width):
        cols = basis[lo:lo + width]
        prim, jac = jax.vmap(lambda t: jax.jvp(image, (x0,), (t,)), out_axes=(None, 0))(cols)
        part = jnp.tensordot(x_dot[lo:lo + width], jac, axes=1)
        out = prim if out is None else out
        t_out = part if t_out is None else t_out + part
    return out, t_out


def _local_tangent(scene: Scene, local, cfg: PassConfig, seed, spp: int, buffers=None):
    """The image's derivative along the tangents of ``local`` (values path replay covers), as
    one linear map: applied by one directional derivative, transposed (jax.grad) by path replay
    (from the image's sample radiances ``buffers``, one per pass, where given)."""
    from .kernels.ad import linear_map
    from .integrator.replay import with_leaves, with_leaves_values

    names = tuple(n for n, _, _ in local)

    def forward(res, tangents):
        # One directional derivative along the tangents (jax.jacfwd batches it): reverse mode
        # transposes this map by path replay, never through the passes, so it needs no columns.
        seed_, scene_, _ = res
        values = tuple(with_leaves_values(scene_, names))
        tangents = tuple(jnp.asarray(t).astype(v.dtype) for t, v in zip(tangents, values, strict=True))
        return jax.jvp(lambda vals: _render_passes(with_leaves(scene_, names, vals), cfg, seed_, spp),
                       (values,), (tangents,))[1]

    def backward(res, ct):
        seed_, scene_, buffers_ = res
        return _replay(scene_, names, cfg, seed_, spp, ct, buffers_)

    return linear_map(forward, backward, (seed, scene, buffers), tuple(t for _, _, t in local))


def _replay(scene: Scene, names: tuple, cfg: PassConfig, seed, spp: int, ct, buffers=None):
    """Cotangents of the leaves ``names`` for the image cotangent ``ct``, pass by pass
    (``buffers``: the passes' sample radiances, else the replay renders them)."""
    from .integrator.replay import replay_config

    rcfg = replay_config(cfg)
    ct = ct / spp
    grads = None
    for pi, kv in _passes(cfg, spp):
        g = _replay_step(scene, names, rcfg, seed, np.int32(pi), np.int32(kv), ct,
                         None if buffers is None else buffers[pi])
        grads = g if grads is None else jax.tree_util.tree_map(jnp.add, grads, g)
    return tuple(grads)


@functools.lru_cache(maxsize=None)
def _replay_jit():
    from .integrator.replay import replay_pass

    return jax.jit(replay_pass, static_argnames=("names", "cfg"))


def _replay_step(scene, names, cfg, seed, pass_index, k_valid, ct, radiance=None):
    return _replay_jit()(scene, names, cfg, seed, pass_index, k_valid, ct, radiance)


_render_ad.defjvp(_render_ad_jvp, symbolic_zeros=True)


def _check_spp(spp) -> None:
    options.check_spp(spp)


@dataclass
class PassInfo:
    """What one pass did: samples per pixel so far, samples dropped, seconds of the pass."""

    spp_done: int
    nonfinite: int
    seconds: float


class RenderSession:
    """A progressive render: compile once, then run passes; the image is available after each.

    Args:
      scene: a built :class:`Scene` (one frame).
      spp: samples per pixel in all.
      key: int seed or JAX PRNG key (to :func:`render` also a traced integer, under ``jax.jit``).
      depth: longest path in segments (default: the scene's DEPTH).
      filter: 'box' (the seed's), 'tent' or 'gaussian'.
      nee: next-event estimation with MIS (False: plain path tracing).
      rng: the sampler: ``"sobol"`` (default: Owen-scrambled Sobol points, a pixel's samples
        stratified in every pair of dimensions of a vertex; Burley 2020), ``"hash"``
        (independent uniforms from a counter hash) or ``"threefry"`` (JAX's generator, for
        comparison). Each keys its numbers by (seed, pixel, sample index, bounce, purpose).
      light_sampling: how next-event estimation picks a point on a cube light: ``"area"``
        (default: uniform on the faces the shading point can see) or ``"solid_angle"`` (faces
        near the point uniform in solid angle, Urena et al. 2013: about 25% fewer samples to an
        error on the seed scene, but 1.5-1.7x the time per sample on the CPU; docs/PERF.md).
      execution: how the passes run, a :class:`jaxpt.Execution` (``spp_per_pass``,
        ``pool_size``, ``variant``, ``devices``, ``reduction``, ``fences``); its fields may also
        be given as keywords (``RenderSession(scene, spp=64, devices="all")``), which replace
        those of ``execution``. ``self.execution`` holds the one used.
      noise: estimate the image's error from its passes as they run (``self.noise``, a
        :class:`jaxpt.metrics.PassNoise`; ``self.noise.relmse()`` needs no reference). Each
        pass then updates its statistics on the device (four more film-sized arrays), so it
        is off by default. Without ``spp_per_pass``, a pass then holds at most ``spp // 32``
        and at most 16 samples per cell, so that there are passes to estimate from, and a
        target is seen soon after it is met.
    """

    def __init__(self, scene: Scene, *, spp: int, key=0, depth: int | None = None,
                 filter: options.Filter = "box", nee: bool = True, rng: options.Rng = DEFAULT_RNG,
                 light_sampling: options.LightSampling = "area", noise: bool = False,
                 execution: options.Execution | None = None, **execution_kw):
        _check_spp(spp)
        for name, value in (("filter", filter), ("rng", rng), ("light_sampling", light_sampling)):
            options.check(name, value)
        ex = options.execution(execution, execution_kw, "RenderSession")
        spp_per_pass, pool_size, devices = ex.spp_per_pass, ex.pool_size, ex.devices
        cam = scene.camera
        layout = FilmLayout(cam.width, cam.height, filter)
        device_list = None
        if devices is not None:
            from .parallel import distributed

            device_list = distributed.resolve_devices(devices)
            k = spp_per_pass or distributed.balanced_spp_per_pass(layout.n_cells, spp, len(device_list))
        else:
            k = spp_per_pass or default_spp_per_pass(layout.n_cells, spp)
        if noise and spp_per_pass is None:  # passes enough for the estimate to rest on
            k = min(k, max(1, int(spp) // NOISE_PASSES), NOISE_MAX_SPP_PER_PASS)
        pool = int(pool_size or default_pool_size())
        pool = round_up(max(1, min(pool, k * layout.n_cells)), LANE_BLOCK)
        depth = scene.depth if depth is None else int(depth)
        if depth < 0:
            raise ValueError(f"depth must be >= 0, got {depth}")
        if scene.meshes is not None:  # an Embree mesh scene made in another process: built here
            from .kernels.embree import prepare

            prepare(scene)
        self.scene = scene
        self._spp = int(spp)
        self.seed = seed_from_key(key)
        self._platform = (device_list or jax.devices())[0].platform  # where the pass runs
        fences = self._platform == "cpu" if ex.fences is None else bool(ex.fences)
        self.execution = ex
        self.cfg = PassConfig(layout=layout, spp_per_pass=int(k), depth=depth, nee=bool(nee),
                              pool_size=pool, variant=ex.variant, rng=rng, light_sampling=light_sampling,
                              fences=fences)
        self.spp_done = 0
        self.nonfinite_samples = 0
        self.segments = 0
        self.render_seconds = 0.0
        self.compile_seconds = None
        # True: the compiled pass came from the program cache (jaxpt.integrator.program_cache,
        # on only under the command line), nothing traced; False: compiled (and stored); None:
        # that cache was off.
        self.program_loaded = None
        self._loaded_untried = True  # a loaded program that has not run a pass yet
        self._pass_index = 0
        self._compiled = None
        self.device_list = device_list
        self.reduction = ex.reduction
        self.noise = PassNoise(min_passes=NOISE_MIN_PASSES) if noise else None
        self._sharded = None
        if device_list is None:
            self._total = jnp.zeros((cam.height, cam.width, 3), scene.camera.eye.dtype)
        else:
            from .parallel import distributed

            self._sharded = distributed.sharded_state(scene, self.cfg, self.seed, self._spp, device_list,
                                                      ex.reduction)
            self._total = distributed.zeros_replicated((cam.height, cam.width, 3),
                                                       np.dtype(scene.camera.eye.dtype),
                                                       self._sharded.mesh)

    @property
    def spp(self) -> int:
        """Samples per pixel the session renders in all. It may be raised between passes (a
        progressive render: :func:`jaxpt.converge.convergence` stops at each of its points),
        or lowered as far as ``spp_done``; the passes still to run are planned anew."""
        return self._spp

    @spp.setter
    def spp(self, value: int) -> None:
        value = int(value)
        if value < max(1, self.spp_done):
            raise ValueError(f"spp must be >= {max(1, self.spp_done)} (the samples done), got {value}")
        _check_spp(value)
        self._spp = value
        if self._sharded is not None:
            self._sharded.replan(self._pass_index, value - self.spp_done, self.cfg.spp_per_pass)

    @property
    def n_devices(self) -> int:
        """Devices the passes run on (1 for the default single-device path)."""
        return 1 if self.device_list is None else len(self.device_list)

    @property
    def device_spp(self) -> list[int]:
        """Samples per pixel done by each device (they add up to ``spp_done``)."""
        return [self.spp_done] if self._sharded is None else list(self._sharded.device_spp)

    @property
    def features(self) -> tuple[str, ...]:
        f = set(self.scene.features.names())
        if self.cfg.nee and self.scene.emitters is not None:
            f.add("nee")
        f.add(f"filter:{self.cfg.layout.filter}")
        return tuple(sorted(f))

    @property
    def done(self) -> bool:
        return self.spp_done >= self.spp

    def _args(self, k_valid, index=None):
        """The pass program's arguments for pass ``index`` (default: the next one): a global
        pass with devices, else single-device pass ``q = index``."""
        index = self._pass_index if index is None else index
        if self._sharded is not None:
            q, kv = self._sharded.pass_args(index)
            return (self._sharded.scene, self._total, self._sharded.seed, q, kv)
        return (self.scene, self._total, np.uint32(self.seed), np.int32(index), np.int32(k_valid))

    def compile(self) -> float:
        """Compile the pass program (once); returns the seconds it took."""
        if self._compiled is None:
            t0 = time.perf_counter()
            from .integrator import program_cache

            fn, name, static, devices, salt = self._program()
            self._compiled, self.program_loaded = program_cache.compile_program(
                fn, name, self._args(self.cfg.spp_per_pass), static, compiler_options(self._platform),
                devices, salt)
            self.compile_seconds = time.perf_counter() - t0
        return self.compile_seconds

    def _program(self):
        """(the jitted pass, its name, its static arguments, the devices it runs on in the
        order it assigns them, what else determines it) for ``program_cache``."""
        if self._sharded is None:
            return pass_step, "pass_step", {"cfg": self.cfg}, list(self._total.devices()), ()
        mesh = self._sharded.mesh  # make_step(cfg, mesh, reduction) closes over these
        return (self._sharded.step_fn, "sharded_pass", {}, list(mesh.devices.flat),
                (self.cfg, self.reduction, mesh.axis_names, mesh.devices.shape))

    def _recompile_loaded(self) -> bool:
        """A program from the program cache failed its first pass: drop its entry, and compile
        the pass afresh when its input sum survived (the call failed before donating it)."""
        from .integrator import program_cache

        program_cache.discard(self._compiled)
        self._loaded_untried = False
        if self._total.is_deleted():
            return False
        t0 = time.perf_counter()
        fn, _, static, _, _ = self._program()
        self._compiled = fn.lower(*self._args(self.cfg.spp_per_pass), **static).compile(
            compiler_options(self._platform))
        self.program_loaded = False
        self.compile_seconds = (self.compile_seconds or 0.0) + time.perf_counter() - t0
        return True

    def step(self) -> PassInfo:
        """Run the next pass (blocking until it is done)."""
        if self.done:
            raise RuntimeError("all samples are done")
        if self._sharded is not None:
            k_valid = sum(kv for _, kv in self._sharded.plan[self._pass_index])
        else:
            k_valid = min(self.cfg.spp_per_pass, self.spp - self.spp_done)
        info = self._run(self._pass_index, k_valid)
        self._pass_index += 1
        return info

    def run_sub_pass(self, q: int, k_valid: int) -> PassInfo:
        """Single-device sessions: run pass ``q`` (sample indices ``q*k ...``) with ``k_valid``
        samples per cell into the running sum, outside the order 0, 1, 2, ... that ``step``
        follows; for another split of the passes (:mod:`jaxpt.parallel.workers`)."""
        if self._sharded is not None:
            raise ValueError("run_sub_pass: single-device sessions only (devices=None)")
        return self._run(q, k_valid)

    def _run(self, index: int, k_valid: int) -> PassInfo:
        self.compile()
        t0 = time.perf_counter()
        try:
            total, nonfinite, segments = self._compiled(*self._args(k_valid, index))
            total.block_until_ready()
        except Exception:
            if not (self.program_loaded and self._loaded_untried) or not self._recompile_loaded():
                raise
            t0 = time.perf_counter()
            total, nonfinite, segments = self._compiled(*self._args(k_valid, index))
            total.block_until_ready()
        self._loaded_untried = False
        dt = time.perf_counter() - t0
        self._total = total
        self.spp_done += k_valid
        if self._sharded is not None:
            from .parallel.distributed import host_value

            for d, (_, kv) in enumerate(self._sharded.plan[index]):
                self._sharded.device_spp[d] += kv
            nonfinite, segments = host_value(nonfinite), host_value(segments)
        if self.noise is not None:  # on the device
            self.noise.add_running_sum(self.device_sum(), self.spp_done)
        nf = int(nonfinite)
        self.nonfinite_samples += nf
        self.segments += int(segments)
        self.render_seconds += dt
        return PassInfo(self.spp_done, nf, dt)

    def passes(self):
        """Iterate over the remaining passes."""
        while not self.done:
            yield self.step()

    def _host_total(self):
        return self._total.addressable_data(0) if self._sharded is not None else self._total

    def device_sum(self):
        """The film's running sum as a JAX array on its device (this host's copy with devices),
        copied, since the next pass donates the film's buffer: for statistics kept on the
        device (:class:`jaxpt.metrics.PassNoise`)."""
        return self._host_total().copy()

    def running_sum(self) -> np.ndarray:
        """The film's running sum, (H, W, 3) in the scene's dtype: the image times ``spp_done``
        (with devices: this host's copy of the replicated sum)."""
        return np.asarray(self._host_total())

    def image(self) -> np.ndarray:
        """The current estimate, (H, W, 3) float32 linear radiance (zeros before any pass)."""
        if self.spp_done == 0:
            return np.zeros(self._total.shape, np.float32)
        return np.asarray(self._host_total() / self.spp_done, np.float32)


def render(scene: Scene, *, spp: int, key=0, depth: int | None = None, filter: options.Filter = "box",
           nee: bool = True, gradient: options.Gradient = "exact", loop: options.Loop = "while",
           rng: options.Rng = DEFAULT_RNG, light_sampling: options.LightSampling = "area",
           execution: options.Execution | None = None, **execution_kw):
    """Render one built frame. Returns (H, W, 3) float32 linear radiance.

    See :class:`RenderSession` for most arguments. Differentiable: when ``scene`` holds
    tracers (inside ``jax.jvp``, ``jax.jacfwd``, ``jax.grad``...) the result is a traced
    array.

    Args:
      gradient: how derivatives with respect to values that move rays are formed. ``"exact"``:
        for ``camera.focus_distance`` and ``camera.fovy`` each sample's film position moves
        instead of its ray, so the derivative includes visibility changes at silhouettes
        (needs filter 'tent' or 'gaussian'); an IOR's is a central difference on the same key
        (step ``IOR_STEP``), which includes the edges seen through the glass. ``"naive"``
        differentiates each ray (misses visibility; for comparison).
      loop: ``"while"`` (path regeneration, the default) or ``"scan"`` (a bounded ``lax.scan``
        over DEPTH without regeneration, one pool per pass; for comparison). Both are
        differentiable in forward and reverse mode (docs/GRADIENTS.md).
      execution: as for :class:`RenderSession` (its fields also as keywords); ``devices``
        renders the primal image with ``loop="while"`` only.
    """
    options.check("gradient", gradient)
    options.check("loop", loop)
    ex = options.execution(execution, execution_kw, "render")
    traced = _is_traced(scene) or isinstance(key, jax.core.Tracer)
    if ex.devices is not None and (traced or loop != "while"):
        raise ValueError("devices= renders the primal image with loop='while' only; differentiate "
                         "a single-device render (devices=None)")
    if not traced and loop == "while":
        s = RenderSession(scene, spp=spp, key=key, depth=depth, filter=filter, nee=nee, rng=rng,
                          light_sampling=light_sampling, execution=ex)
        for _ in s.passes():
            pass
        return s.image()
    base = RenderSession(scene, spp=spp, key=0, depth=depth, filter=filter, nee=nee, rng=rng,
                         light_sampling=light_sampling, execution=ex,
                         spp_per_pass=ex.spp_per_pass or (1 if loop == "scan" else None))
    cfg = dataclasses.replace(base.cfg, loop=loop, gradient="none")
    if isinstance(key, jax.core.Tracer) and jnp.issubdtype(key.dtype, jnp.integer):
        seed = key.astype(jnp.uint32)  # a traced integer key (e.g. under jax.jit): the same bits
    else:
        seed = np.uint32(seed_from_key(key))
    return _render_ad(cfg, int(spp), gradient, seed, scene)


del sampling
