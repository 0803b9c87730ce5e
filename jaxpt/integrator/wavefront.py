"""The integrator: one ``lax.while_loop`` over a fixed-size pool of paths.

Each iteration runs the wavefront stages of pbrt-v4 over every lane of the pool: hand fresh
camera samples to dead lanes (path regeneration through an exclusive prefix sum over a
global sample counter), intersect, add emission (MIS-weighted), next-event estimation with a
shadow ray, sample the BSDF, Russian roulette, and write finished paths into the pass buffer.
Random numbers are keyed by (cell, sample index, bounce, purpose), never by lane.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..kernels import media as medium_k
from ..kernels import sampling
from ..kernels.fusion import fence, fences, on_cpu, traced_one
from ..kernels.camera import generate_ray
from ..kernels.film import FilmLayout, film_point
from ..kernels.lights import light_pdf, power_heuristic, power_heuristic_inv, sample_light
from ..kernels.materials import eval_bsdf, has_continuous, sample_bsdf
from ..kernels.shapes import Hit, SurfacePoint, nearest_hit_lanes, offset_origin, surface_point
from ..kernels.vecmath import dot
from .. import options
from ..options import DEFAULT_RNG

_LANE_FIELDS = ("sid", "key", "s_index", "o", "d", "beta", "L", "bounce", "pdf_prev", "delta_prev", "eta2",
                "medium", "v_prev")

# Random-number purposes (the last word of the key).
P_JITTER, P_LENS, P_LOBE, P_DIR, P_FRESNEL, P_PICK, P_FACE, P_LIGHT, P_RR = range(9)
P_MCHAN, P_MDIST, P_PHASE = 9, 10, 11  # media: channel pick, free path, phase direction


@dataclass(frozen=True)
class PassConfig:
    """Static configuration of one compiled pass."""

    layout: FilmLayout
    spp_per_pass: int  # samples per cell per pass (buffer slots)
    depth: int  # longest path in segments
    nee: bool
    pool_size: int  # lanes in the path pool
    variant: options.Variant = "regen"  # the pool's strategy (jaxpt.options)
    rr_start: int = 3  # Russian roulette from this many segments on
    loop: options.Loop = "while"  # "while" (regeneration) or "scan" (bounded, no regeneration)
    gradient: options.CameraGradient = "none"  # camera derivative: "none", "exact" (film
    # reparametrisation) or "naive"
    rng: options.Rng = DEFAULT_RNG  # "sobol" (Owen-scrambled Sobol, per-pixel dimension pairs;
    # the default), "hash" (independent uniforms from the triple32 counter hash) or "threefry"
    # (JAX's, for comparison)
    light_sampling: options.LightSampling = "area"  # cube lights: "area" or "solid_angle"
    # (spherical rectangles for near faces; fewer samples to an error, dearer per sample on the
    # CPU: docs/PERF.md)
    fences: bool = False  # fusion fences (jaxpt.kernels.fusion): stage outputs computed once and
    # stored, not recomputed in each consumer; on by default on a CPU (docs/PERF.md)
    dropped: options.Dropped = "zero"  # what a sample the film guard drops (non-finite) writes: "zero"
    # (images) or "nan" (path replay: the sample is then left out of the derivative)
    lens: options.Lens = "disk"  # camera rays' lens points: "disk" (the image) or "rim" (uniform on the
    # lens's edge: the boundary term of the aperture derivative)
    compact_shadows: bool = True  # in media, shadow rays' steps past the first boundary on the
    # lanes that need them only (a while loop: path replay, which transposes the stages, turns it
    # off; the values are the same)

    def __post_init__(self):
        for name, value in (("variant", self.variant), ("loop", self.loop), ("rng", self.rng),
                            ("light_sampling", self.light_sampling), ("dropped", self.dropped),
                            ("lens", self.lens)):
            options.check(name, value)
        options.check("gradient", self.gradient, options.CHOICES["camera_gradient"])

    @property
    def k(self) -> int:
        """Deprecated: ``spp_per_pass``."""
        warnings.warn("PassConfig.k is deprecated; use .spp_per_pass", DeprecationWarning, stacklevel=2)
        return self.spp_per_pass

    @property
    def pool(self) -> int:
        """Deprecated: ``pool_size``."""
        warnings.warn("PassConfig.pool is deprecated; use .pool_size", DeprecationWarning, stacklevel=2)
        return self.pool_size


class PoolState(NamedTuple):
    """Loop state: one entry per lane unless noted."""

    next_id: jax.Array  # () next sample id of the pass to hand out
    sid: jax.Array  # (P,) sample id in the pass, -1 when the lane is free
    key: jax.Array  # (P,) uint32 hash of (seed, cell, sample index): a bounce's key is one mix
    # away (rng "hash"); hash of (seed, cell) (rng "sobol"); unused, zero, with "threefry"
    o: jax.Array  # (P,3) ray origin
    d: jax.Array  # (P,3) unit ray direction
    beta: jax.Array  # (P,3) path throughput
    L: jax.Array  # (P,3) radiance gathered so far
    bounce: jax.Array  # (P,) segments traced
    pdf_prev: jax.Array  # (P,) solid-angle density of the last BSDF sample (MIS)
    delta_prev: jax.Array  # (P,) last event was a delta lobe or the camera
    eta2: jax.Array  # (P,) product of refraction (n_t/n_i)^2 factors: roulette ignores them
    buffer: jax.Array  # (k*n_cells, 3) radiance of finished samples
    nonfinite: jax.Array  # () samples dropped by the film guard
    segments: jax.Array  # () path segments traced (for statistics)
    medium: jax.Array | None = None  # (P,) material id of the medium the ray is in, -1 none
    v_prev: jax.Array | None = None  # (P,3) last scattering vertex (MIS across matched boundaries)
    s_index: jax.Array | None = None  # (P,) uint32 the lane's sample index in its cell (rng "sobol")


def _permute_lanes(st: PoolState, variant: str) -> PoolState:
    """Reorder the lanes of the pool: live lanes first (compact) or by direction octant (sort)."""
    free = st.sid < 0
    n = free.shape[0]
    if variant == "compact":
        live = ~free
        n_live = jnp.sum(live, dtype=jnp.int32)
        dest = jnp.where(live, jnp.cumsum(live, dtype=jnp.int32) - 1,
                         n_live + jnp.cumsum(free, dtype=jnp.int32) - 1)
        perm = jnp.zeros(n, jnp.int32).at[dest].set(jnp.arange(n, dtype=jnp.int32))
    else:
        octant = jnp.sum((st.d > 0).astype(jnp.int32) * jnp.array([[1, 2, 4]], jnp.int32), axis=-1)
        perm = jnp.argsort(jnp.where(free, 8, octant)).astype(jnp.int32)
    moved = {f: getattr(st, f)[perm] for f in _LANE_FIELDS if getattr(st, f) is not None}
    return st._replace(**moved)


def _running_count(flags):
    """Inclusive prefix count of a (P,) boolean, as int32: ``cumsum(flags)``, bit for bit. For
    pools of a multiple of 128 lanes the count within each row of 128 is a product with a
    triangular matrix of ones (exact: integers below 2^24), and only the 128-times shorter
    column of row totals is a prefix sum; XLA's CPU prefix sum over the whole pool (a
    reduce-window) took about 3% of the seed scene's pass."""
    n = flags.shape[0]
    if n % 128 or not on_cpu():  # (on a GPU the product made the pass take 2.5x longer to compile)
        return jnp.cumsum(flags, dtype=jnp.int32)
    x = flags.reshape(n // 128, 128).astype(jnp.float32)
    tri = jnp.triu(jnp.ones((128, 128), jnp.float32))
    in_row = jnp.dot(x, tri, precision=jax.lax.Precision.HIGHEST).astype(jnp.int32)
    total = in_row[:, -1]
    return (in_row + (jnp.cumsum(total) - total)[:, None]).reshape(n)


def _scoped(name: str, fn):
    """``fn`` run under ``jax.named_scope(name)``: the stages carry their names into the
    compiled program, so a profile attributes time to them."""
    def run(*args):
        with jax.named_scope(name):
            return fn(*args)
    return run


def cell_sample_index(cfg: PassConfig, sid, pass_index):
    """(cell, global sample index) of a pass sample id."""
    n_cells = cfg.layout.n_cells
    j = sid // n_cells
    cell = sid % n_cells
    return cell, pass_index * cfg.spp_per_pass + j


def lane_hash(seed, cell, s, bounce, rng: str = "hash"):
    """Per-(sample, bounce) key; every random number of that vertex derives from it."""
    if rng == "threefry":
        return sampling.threefry_chain(seed, cell, s, bounce)
    return bounce_hash(sampling.hash_u32(seed, cell, s), bounce)


def bounce_hash(sample_key, bounce):
    """``lane_hash`` from the sample's key ``hash_u32(seed, cell, s)``, which the pool keeps per
    lane: the hash is a chain, so this is the same value for one mix instead of four."""
    return sampling.mix32(sample_key ^ jnp.asarray(bounce).astype(jnp.uint32))


def draw(base, purpose: int, n: int, rng: str = "hash"):
    """``n`` uniforms for one purpose from a lane key (one mix each). Shapes: base (...,)."""
    words = np.array([(purpose << 8) | i for i in range(n)], np.uint32).reshape((1,) * base.ndim + (n,))
    if rng == "threefry":
        return sampling.uniform_from_u32(sampling.threefry_chain(base[..., None], words))
    return sampling.uniform_from_u32(sampling.mix32(base[..., None] ^ words))


# rng "sobol": the one-dimensional purposes of a vertex share Sobol pairs (purpose: (pair, axis)).
_SOBOL_PAIRS = {P_PICK: (P_PICK, 0), P_FACE: (P_PICK, 1), P_LOBE: (P_LOBE, 0), P_FRESNEL: (P_LOBE, 1),
                P_MCHAN: (P_MCHAN, 0), P_MDIST: (P_MCHAN, 1)}


def _sobol_slot(purpose: int, n: int):
    """(purpose whose Sobol point is drawn, axis of it; None: the whole draw) of a draw."""
    if n == 1 and purpose in _SOBOL_PAIRS:
        return _SOBOL_PAIRS[purpose]
    return purpose, None


def sobol_draw(cell_key, s, bounce, purpose: int, n: int):
    """``n`` (1 or 2) uniforms of sample ``s`` for one (bounce, purpose) of a cell: scrambled
    Sobol points whose scramble keys depend on the cell (``cell_key = hash_u32(seed, cell)``),
    the bounce and the purpose, never on the sample (rng "sobol"). Paired one-dimensional
    purposes (``_SOBOL_PAIRS``) are the two axes of one point, computed once (XLA's CSE)."""
    purpose, axis = _sobol_slot(purpose, n)
    dim = (jnp.asarray(bounce).astype(jnp.uint32) << np.uint32(8)) | np.uint32(purpose)
    dim_key = sampling.mix32(cell_key ^ dim)
    if axis is None:
        return sampling.uniform_from_u32(sampling.sobol_u32(s, dim_key, n))
    return sampling.uniform_from_u32(sampling.sobol_u32(s, dim_key, 2))[..., axis:axis + 1]


def camera_uniforms(seed, cell, s, rng: str = DEFAULT_RNG):
    """(in-cell jitter (2,), lens uniforms (2,)) of a sample, from one key of its bounce 0.
    The resolve recomputes them (film positions) instead of storing them per sample."""
    if rng == "sobol":
        ck = sampling.hash_u32(seed, cell)
        return sobol_draw(ck, s, 0, P_JITTER, 2), sobol_draw(ck, s, 0, P_LENS, 2)
    base = lane_hash(seed, cell, s, 0, rng)
    return draw(base, P_JITTER, 2, rng), draw(base, P_LENS, 2, rng)


def camera_sample(scene, cfg: PassConfig, seed, pass_index, sid):
    """Camera ray of one pass sample, the sample's key (see ``PoolState.key``) and its index."""
    cell, s = cell_sample_index(cfg, sid, pass_index)
    dt = scene.camera.eye.dtype
    jit, u_lens = fence(camera_uniforms(seed, cell, s, cfg.rng))
    # (the same hash chain as inside camera_uniforms: XLA computes it once)
    if cfg.rng == "hash":
        key = sampling.hash_u32(seed, cell, s)
    elif cfg.rng == "sobol":  # the cell's key; the lane keeps the sample index (returned below)
        key = sampling.hash_u32(seed, cell)
    else:
        key = jnp.zeros((), jnp.uint32)
    x, y = film_point(cfg.layout, cell, jit.astype(dt))
    o, d = generate_ray(scene.camera, x, y, u_lens.astype(dt), scene.features.thin_lens, cfg.lens == "rim")
    return o, d, key, jnp.asarray(s).astype(jnp.uint32)


class Vertex(NamedTuple):
    """Stage outputs of ``intersect`` (one iteration): where every lane's ray ends."""

    active: jax.Array  # (P,) the lane holds a path
    hit: Hit  # nearest hit of the ray
    sp: SurfacePoint  # its surface point
    miss: jax.Array  # (P,) the ray leaves the scene
    wo: jax.Array  # (P,3) unit direction back along the ray
    mid: jax.Array  # (P,) material id at the hit
    front: jax.Array  # (P,) the ray hits the front of the surface


class Flight(NamedTuple):
    """Stage outputs of the media free flight (scenes with media only)."""

    scat: jax.Array  # (P,) the lane scatters in its medium before it reaches the surface
    x_s: jax.Array  # (P,3) the scattering point (where scat)


class Scattered(NamedTuple):
    """Stage outputs of ``scatter``: the next segment's direction and MIS state."""

    wi: jax.Array  # (P,3) unit direction of the next segment
    pdf: jax.Array  # (P,) its solid-angle density (MIS; the last vertex's at a matched boundary)
    delta: jax.Array  # (P,) a delta lobe was chosen (likewise)
    matched: jax.Array | None  # (P,) straight on through a matched boundary (media only)


def _at_scatter(fl: Flight | None, x):
    """``x`` (per-lane points), the scattering point instead where a lane scattered in a
    medium; ``x`` itself without media."""
    return x if fl is None else jnp.where(fl.scat[:, None], fl.x_s, x)


class Program(NamedTuple):
    """The loop of one pass, as functions of the pool state (``pass_program``)."""

    init: PoolState  # every lane free, nothing written
    cond: object  # (st) -> the pass has samples left to hand out or paths in flight
    body: object  # (st) -> st: one iteration (regenerate, then ``vertex``)
    regenerate: object  # (st) -> (st, active): camera rays for free lanes
    vertex: object  # (st, active) -> st: the stages after regenerate, through the write


def pass_program(scene, cfg: PassConfig, seed, pass_index, k_valid) -> Program:
    """The stages of one pass of ``k_valid * n_cells`` samples (traced count) over ``scene``
    (``run_pass`` runs them; path replay re-runs ``vertex`` on a scene of other values)."""
    feats = scene.features
    lay = cfg.layout
    n_buf = cfg.spp_per_pass * lay.n_cells
    scan = cfg.loop == "scan"
    P = n_buf if scan else cfg.pool_size
    n_total = k_valid * lay.n_cells
    dt = scene.camera.eye.dtype
    mats = scene.materials
    do_nee = cfg.nee and scene.emitters is not None
    by_angle = cfg.light_sampling == "solid_angle"
    nee_lobes = ("diffuse" in feats.lobes) or ("glossy" in feats.lobes)
    med = feats.media
    media = scene.media
    seed = jnp.asarray(seed, jnp.uint32)

    def nearest(o, d, mesh_tmax=None, mesh_any_hit=False):
        return nearest_hit_lanes(scene, o, d, mesh_tmax=mesh_tmax, mesh_any_hit=mesh_any_hit)
    if scene.meshes is None:
        def hit_fn(o, d, live):
            return nearest(o, d)
    else:  # lanes without a path skip the BVH: tmax 0 (docs/PERF.md)
        def hit_fn(o, d, live):
            return nearest_hit_lanes(scene, o, d, mesh_tmax=jnp.where(live, jnp.inf, 0.0))
    surf_fn = jax.vmap(lambda h, o, d: surface_point(scene, h, o, d))

    def lane_keys(sid, key, bounce):
        if cfg.rng == "hash":
            return bounce_hash(key, bounce)
        cell, s = cell_sample_index(cfg, jnp.maximum(sid, 0), pass_index)
        return lane_hash(seed, cell, s, bounce, cfg.rng)

    permute = cfg.variant in ("compact", "sort") and not scan
    regen = cfg.variant in ("regen", "sort") and not scan

    # The stages of one iteration, in order. Each takes the pool state (and the stage outputs
    # it reads) and returns the state it updates. Media code is traced only where the scene
    # has media (``med``): the free flight stage and the ``media_*`` hooks of the others.

    def regenerate(st: PoolState):
        """Camera rays for free lanes (regeneration), or for all lanes once every lane is free
        (masking). Returns the state and the lanes that hold a path."""
        free = st.sid < 0
        want = free if regen else free & jnp.all(free)
        rank = _running_count(want) - 1
        new_id = st.next_id + rank
        give = want & (new_id < n_total)
        next_id = jnp.minimum(st.next_id + jnp.sum(want, dtype=jnp.int32), n_total)
        with jax.named_scope("camera"):
            # The seed and pass index as per-lane arrays, stored with the ids: a scalar of the
            # loop's state read in a per-lane fusion is loaded again for every lane, and LLVM then
            # leaves the loop unvectorized (the camera was a tenth of the seed scene's pass).
            ids, seeds, passes, axes = jnp.where(give, new_id, 0), seed, pass_index, (0, None, None)
            if on_cpu():
                ids, seeds, passes = fence((ids, jnp.full((P,), seed), jnp.full((P,), pass_index)))
                axes = (0, 0, 0)
            co, cd, ckey, cs = jax.vmap(lambda i, s_, p_: camera_sample(scene, cfg, s_, p_, i),
                                        in_axes=axes)(ids, seeds, passes)
            co, cd = fence((co, cd))
        g3 = give[:, None]
        st = st._replace(
            next_id=next_id, sid=jnp.where(give, new_id, st.sid), key=jnp.where(give, ckey, st.key),
            s_index=jnp.where(give, cs, st.s_index) if cfg.rng == "sobol" else None,
            o=jnp.where(g3, co, st.o), d=jnp.where(g3, cd, st.d), beta=jnp.where(g3, 1.0, st.beta),
            L=jnp.where(g3, 0.0, st.L), bounce=jnp.where(give, 0, st.bounce),
            pdf_prev=jnp.where(give, 0.0, st.pdf_prev), delta_prev=jnp.where(give, True, st.delta_prev),
            eta2=jnp.where(give, 1.0, st.eta2))
        if med:  # a new path starts in the camera's medium, its last scattering vertex on the lens
            st = st._replace(medium=jnp.where(give, media.camera, st.medium),
                             v_prev=jnp.where(g3, co, st.v_prev))
        # The lanes' state once: unfenced, every later stage recomputed the selects (and the
        # prefix sum behind them) in its fusions, which LLVM then left unvectorized.
        st = st._replace(**fence({f: getattr(st, f) for f in _LANE_FIELDS if getattr(st, f) is not None}))
        return st, st.sid >= 0

    def intersect(st: PoolState, active):
        """Nearest hit and surface point of every lane's ray; the paths' bounce counts advance."""
        with jax.named_scope("intersect"):
            hit = fence(hit_fn(st.o, st.d, active))
        with jax.named_scope("surface"):
            sp = fence(surf_fn(hit, st.o, st.d))
        st = st._replace(bounce=st.bounce + active.astype(jnp.int32))
        miss = hit.kind < 0
        wo = -st.d
        return st, Vertex(active, hit, sp, miss, wo, sp.material, dot(wo, sp.n) > 0)

    def vertex_rand(st: PoolState):
        """``rand(purpose, n)``: the (P, n) uniforms of one purpose at this vertex, keyed by
        (cell, sample index, bounce, purpose)."""
        with jax.named_scope("rng"):
            if cfg.rng != "sobol":
                base = lane_keys(st.sid, st.key, st.bounce)
        pairs = {}  # rng "sobol": a vertex's Sobol pairs, each drawn once (its two purposes)

        def rand(purpose, n):
            with jax.named_scope("rng"):
                if cfg.rng == "sobol":
                    pair, axis = _sobol_slot(purpose, n)
                    if axis is None:
                        return fence(sobol_draw(st.key, st.s_index, st.bounce, purpose, n).astype(dt))
                    if pair not in pairs:
                        pairs[pair] = fence(sobol_draw(st.key, st.s_index, st.bounce, pair, 2).astype(dt))
                    return pairs[pair][:, axis:axis + 1]
                return fence(draw(base, purpose, n, cfg.rng).astype(dt))
        return rand

    def free_flight(st: PoolState, v: Vertex, rand):
        """Media: free flight through each lane's medium up to the surface, or to a scattering
        event (``Flight``); the throughput takes the flight's weight."""
        with jax.named_scope("medium"):
            scat, t_s, w_ff = jax.vmap(
                lambda m_, b_, t_, a, b: medium_k.free_flight(media, m_, b_, t_, a, b))(
                st.medium, st.beta, v.hit.t, rand(P_MCHAN, 1)[:, 0], rand(P_MDIST, 1)[:, 0])
            scat = scat & v.active
            beta = jnp.where(v.active[:, None], st.beta * w_ff, st.beta)
            x_s = st.o + t_s[:, None] * st.d
        return st._replace(beta=beta), Flight(scat, x_s)

    def emission(st: PoolState, v: Vertex, fl: Flight | None):
        """Emission at the hit, MIS-weighted against light sampling where NEE could have found
        it (none where the lane scattered in a medium). Returns the state and the paths that
        end here (a miss, or their last segment)."""
        le = jnp.where((v.front & ~v.miss)[:, None], mats.emission(v.mid), 0.0)
        if do_nee:
            o_l, t_l = media_light_segment(st, v) if med else (st.o, jnp.where(v.miss, 1.0, v.hit.t))
            p_light = _scoped("light_pdf", jax.vmap(
                lambda k_, p_, o_, d_, t_, n_: light_pdf(scene, k_, p_, o_, d_, t_, n_, by_angle)))(
                v.hit.kind, v.hit.prim, o_l, st.d, t_l, v.sp.n)
            p_light = fence(p_light)
            w_e = jnp.where(st.delta_prev, 1.0, power_heuristic(st.pdf_prev, p_light))
            le = le * w_e[:, None]
        if med:
            le = jnp.where(fl.scat[:, None], 0.0, le)
        L = st.L + jnp.where(v.active[:, None], st.beta * le, 0.0)
        end = (v.miss & ~fl.scat) if med else v.miss
        return st._replace(L=L), end | (st.bounce >= cfg.depth)

    def next_event(st: PoolState, v: Vertex, fl: Flight | None, going, rand):
        """Next-event estimation: a light sample, the BSDF (in media: the phase function)
        towards it, and its visibility (a shadow ray; in media: the transmittance)."""
        u_pick = rand(P_PICK, 1)[:, 0]
        u_face = rand(P_FACE, 1)[:, 0]
        u_l = rand(P_LIGHT, 2)
        p_v = _at_scatter(fl, v.sp.p)
        ls = _scoped("sample_light", jax.vmap(
            lambda p_, a, b, c: sample_light(scene, p_, a, b, c, by_angle)))(
            p_v, u_pick, u_face, u_l)
        ls = fence(ls)
        if nee_lobes:
            f_cos, p_b = _scoped("eval_bsdf", jax.vmap(
                lambda m_, wo_, wi_, n_, ns_: eval_bsdf(feats, mats, m_, wo_, wi_, n_, ns_)))(
                v.mid, v.wo, ls.wi, v.sp.n, v.sp.ns)
            f_cos, p_b = fence((f_cos, p_b))
            cont = jax.vmap(lambda m_: has_continuous(feats, mats, m_))(v.mid)
        else:
            f_cos, p_b = jnp.zeros((P, 3), dt), jnp.zeros((P,), dt)
            cont = jnp.zeros((P,), bool)
        so = fence(jax.vmap(offset_origin)(v.sp.p, v.sp.n, v.sp.err, ls.wi))
        if med:
            f_cos, p_b, cont, tr, visible = media_shadow(st, fl, ls, f_cos, p_b, cont, so, going)
        else:
            tr, visible = 1.0, shadow_ray(so, ls, going, cont)
        ok = going & ls.valid & visible & cont
        w_l = power_heuristic_inv(ls.inv_pdf, p_b)
        ok, w_nee = fence((ok, w_l * ls.inv_pdf))
        L = st.L + jnp.where(ok[:, None], st.beta * f_cos * tr * ls.le * w_nee[:, None], 0.0)
        return st._replace(L=L)

    def shadow_ray(so, ls, going, cont):
        """Visibility of the light samples along shadow rays from ``so`` (scenes without media)."""
        far = ls.dist * (1 - 1e-4)  # a hit this far or farther counts as the light
        # (mesh_tmax: the BVH need not look beyond it, and any triangle before it
        # blocks the light, so the first one found will do; lanes whose shadow ray
        # does not count skip the BVH with tmax 0; unused without meshes)
        need = going & ls.valid & cont
        sh = _scoped("shadow", lambda o_, d_, f_: nearest(
            o_, d_, mesh_tmax=f_, mesh_any_hit=True))(so, ls.wi, jnp.where(need, far, 0.0))
        sh = fence(sh)
        return ((sh.kind == ls.kind) & (sh.prim == ls.prim)) | (sh.t >= far)

    def scatter(st: PoolState, v: Vertex, fl: Flight | None, going, end, rand):
        """Sample the BSDF for the next segment (in media: the phase function at scattering
        points, straight on through matched boundaries). Returns the state (throughput and eta2
        take the sample's weight), the sample (``Scattered``) and the paths that end."""
        u_lobe = rand(P_LOBE, 1)[:, 0]
        u_dir = rand(P_DIR, 2)
        u_fr = rand(P_FRESNEL, 1)[:, 0]
        bs = _scoped("sample_bsdf", jax.vmap(
            lambda m_, wo_, n_, a, b, c, ns_: sample_bsdf(feats, mats, m_, wo_, n_, a, b, c, ns_)))(
            v.mid, v.wo, v.sp.n, u_lobe, u_dir, u_fr, v.sp.ns)
        bs = fence(bs)
        matched = None
        if med:
            st, bs, matched = media_scatter(st, v, fl, going, bs, rand)
        st = st._replace(beta=st.beta * bs.weight, eta2=st.eta2 * bs.eta2)
        end = end | ~bs.valid | jnp.all(st.beta <= 0, axis=-1)
        return st, Scattered(bs.wi, bs.pdf, bs.delta, matched), end

    def roulette(st: PoolState, sc: Scattered, end, rand):
        """Russian roulette, unbiased: survivors are reweighted by 1/p (p detached, so that the
        derivative gathered before a survival is kept: jaxpt.kernels.ad). Returns the state and the
        paths that end."""
        p_cont = jax.lax.stop_gradient(jnp.clip(jnp.max(st.beta, axis=-1) * st.eta2, 0.0, 1.0))
        u_rr = rand(P_RR, 1)[:, 0]
        roulette = st.bounce >= cfg.rr_start
        if med:  # not at a matched boundary: no scattering vertex (optional, stays unbiased)
            roulette = roulette & ~sc.matched
        kill = roulette & (u_rr >= p_cont)
        survive = (roulette & ~kill)[:, None]
        beta = jnp.where(survive, st.beta / jnp.where(p_cont > 0, p_cont, 1.0)[:, None], st.beta)
        return st._replace(beta=beta), end | kill

    def advance(st: PoolState, v: Vertex, fl: Flight | None, sc: Scattered, going):
        """The next segment's ray and MIS state of the paths that go on."""
        o_next = _at_scatter(fl, jax.vmap(offset_origin)(v.sp.p, v.sp.n, v.sp.err, sc.wi))
        return st._replace(o=jnp.where(going[:, None], o_next, st.o),
                           d=jnp.where(going[:, None], sc.wi, st.d),
                           pdf_prev=jnp.where(going, sc.pdf, st.pdf_prev),
                           delta_prev=jnp.where(going, sc.delta, st.delta_prev))

    def write(st: PoolState, active, end):
        """Film guard and write-out of the finished paths; their lanes are freed."""
        term = active & end
        finite = jnp.all(jnp.isfinite(st.L), axis=-1)
        nonfinite = st.nonfinite + jnp.sum(term & ~finite, dtype=jnp.int32)
        if scan:  # lane i holds sample i for the whole pass: no write-out needed
            buffer = st.buffer
        else:
            idx = jnp.where(term, st.sid, n_buf)
            mark = jnp.nan if cfg.dropped == "nan" else 0.0
            buffer = st.buffer.at[idx].set(jnp.where(finite[:, None], st.L, mark), mode="drop")
        return st._replace(sid=jnp.where(term, -1, st.sid), buffer=buffer, nonfinite=nonfinite,
                           segments=st.segments + jnp.sum(active, dtype=jnp.int32))

    # Media hooks of the stages above (traced only where ``med``).

    def media_light_segment(st: PoolState, v: Vertex):
        """Origin and length of the segment that emission's light pdf is measured along: from
        the last scattering vertex (matched boundaries are skipped)."""
        with jax.named_scope("medium"):
            return st.v_prev, jnp.where(v.miss, 1.0, jnp.sqrt(jnp.sum((v.sp.p - st.v_prev) ** 2, axis=-1)))

    def media_shadow(st: PoolState, fl: Flight, ls, f_cos, p_b, cont, so, going):
        """NEE with media: the phase function at scattering points; the transmittance along the
        shadow ray (through media and matched boundaries) as its visibility. Returns (f_cos,
        p_b, cont, transmittance, visible)."""
        with jax.named_scope("medium"):
            f_cos = jnp.where(fl.scat[:, None], medium_k.INV_4PI, f_cos)
            p_b = jnp.where(fl.scat, medium_k.INV_4PI, p_b)
            cont = cont | fl.scat
            so = _at_scatter(fl, so)
            if cfg.compact_shadows and not scan:
                tr = medium_k.shadow_transmittance_lanes(scene, so, ls.wi, ls.dist, ls.kind, ls.prim,
                                                         st.medium, going & ls.valid & cont)
            else:
                tr = jax.vmap(lambda o_, w_, d_, k_, p_, m_: medium_k.shadow_transmittance(
                    scene, o_, w_, d_, k_, p_, m_))(so, ls.wi, ls.dist, ls.kind, ls.prim, st.medium)
            return f_cos, p_b, cont, tr, jnp.any(tr > 0, axis=-1)

    def media_scatter(st: PoolState, v: Vertex, fl: Flight, going, bs, rand):
        """Isotropic phase sample at scattering points; straight on through matched boundaries
        (not a scattering vertex: the MIS state of the last vertex is kept); the medium a
        transmitted ray enters and the last scattering vertex. Returns the state, the sample
        and the lanes at a matched boundary."""
        scat = fl.scat
        with jax.named_scope("medium"):
            wi_iso = jax.vmap(sampling.uniform_sphere)(rand(P_PHASE, 2)).astype(dt)
            matched = media.matched[v.mid] & ~scat
            skip = scat | matched
            wi = jnp.where(scat[:, None], wi_iso, jnp.where(matched[:, None], st.d, bs.wi))
            weight = jnp.where(skip[:, None], 1.0, bs.weight)
            valid = skip | bs.valid
            b_eta2 = jnp.where(skip, 1.0, bs.eta2)
            pdf = jnp.where(scat, medium_k.INV_4PI, jnp.where(matched, st.pdf_prev, bs.pdf))
            delta = jnp.where(scat, False, jnp.where(matched, st.delta_prev, bs.delta))
            trans = ~scat & (dot(wi, v.sp.n) * dot(v.wo, v.sp.n) < 0)
            m_cross = jax.vmap(lambda k_, p_, mt, n_, w_, m_: medium_k.crossed(
                media, k_, p_, mt, n_, w_, m_))(v.hit.kind, v.hit.prim, v.mid, v.sp.n, wi, st.medium)
            medium = jnp.where(going & trans, m_cross, st.medium)
            v_next = jnp.where(scat[:, None], fl.x_s, jnp.where(matched[:, None], st.v_prev, v.sp.p))
            v_prev = jnp.where(going[:, None], v_next, st.v_prev)
        bs = bs._replace(wi=wi, weight=weight, pdf=pdf, delta=delta, valid=valid, eta2=b_eta2)
        return st._replace(medium=medium, v_prev=v_prev), bs, matched

    def body(st: PoolState) -> PoolState:
        """One iteration of the loop: the wavefront stages over every lane of the pool."""
        if permute:
            st = _permute_lanes(st, cfg.variant)
        st, active = regenerate(st)
        return vertex(st, active)

    def vertex(st: PoolState, active) -> PoolState:
        """The stages after regenerate: one path vertex of every lane that holds a path."""
        st, v = intersect(st, active)
        rand = vertex_rand(st)
        fl = None
        if med:
            st, fl = free_flight(st, v, rand)
        st, end = emission(st, v, fl)
        going = active & ~end
        if do_nee and (nee_lobes or med):
            st = next_event(st, v, fl, going, rand)
        st, sc, end = scatter(st, v, fl, going, end, rand)
        st, end = roulette(st, sc, end, rand)
        st = advance(st, v, fl, sc, going)
        return write(st, active, end)

    def cond(st: PoolState):
        return (st.next_id < n_total) | jnp.any(st.sid >= 0)

    z3 = jnp.zeros((P, 3), dt)
    init = PoolState(
        next_id=jnp.zeros((), jnp.int32), sid=jnp.full((P,), -1, jnp.int32),
        key=jnp.zeros((P,), jnp.uint32), o=z3, d=z3, beta=z3, L=z3,
        bounce=jnp.zeros((P,), jnp.int32), pdf_prev=jnp.zeros((P,), dt),
        delta_prev=jnp.ones((P,), bool), eta2=jnp.ones((P,), dt),
        buffer=jnp.zeros((0 if scan else n_buf, 3), dt),
        nonfinite=jnp.zeros((), jnp.int32), segments=jnp.zeros((), jnp.int32),
        medium=jnp.full((P,), -1, jnp.int32) if med else None, v_prev=z3 if med else None,
        s_index=jnp.zeros((P,), jnp.uint32) if cfg.rng == "sobol" else None)
    return Program(init, cond, body, regenerate, vertex)


def run_pass(scene, cfg: PassConfig, seed, pass_index, k_valid):
    """Trace one pass: ``k_valid * n_cells`` samples (traced count), buffer of ``k`` slots.

    Returns (buffer (k, cells_h, cells_w, 3), nonfinite count, segments traced)."""
    lay = cfg.layout
    scan = cfg.loop == "scan"
    P = cfg.spp_per_pass * lay.n_cells if scan else cfg.pool_size
    n_total = k_valid * lay.n_cells
    dt = scene.camera.eye.dtype
    prog = pass_program(scene, cfg, seed, pass_index, k_valid)
    with fences(traced_one(k_valid, dt) if cfg.fences else None):
        if cfg.depth <= 0:
            final = prog.init
        elif scan:
            # Bounded: every path ends within DEPTH segments, so DEPTH iterations finish the pass.
            final, _ = jax.lax.scan(lambda st, _: (prog.body(st), None), prog.init, None, length=cfg.depth)
        else:
            final = jax.lax.while_loop(prog.cond, prog.body, prog.init)
    if scan:
        ok = jnp.all(jnp.isfinite(final.L), axis=-1) & (jnp.arange(P, dtype=jnp.int32) < n_total)
        buf = jnp.where(ok[:, None], final.L, 0.0).reshape(cfg.spp_per_pass, lay.cells_h, lay.cells_w, 3)
    else:
        buf = final.buffer.reshape(cfg.spp_per_pass, lay.cells_h, lay.cells_w, 3)
    return buf, final.nonfinite, final.segments
