"""Sample warping functions and a hash-based counter RNG.

Every function here works on a *single* sample: ``u`` is a float32 array of
uniform numbers in [0, 1), vectors are ``(3,)`` arrays. Callers ``jax.vmap``.
All functions are pure, jit-able and branch-free (``jnp.where`` only), keep
float32 / uint32 dtypes explicit (also under ``jax_enable_x64``), and return
finite values for every input in range (square roots of negatives, divisions
by zero and ``log(0)`` are guarded).

Local frames have +z as the axis (normal / lobe axis); ``to_world`` maps a
local direction into the frame built around a world-space unit vector ``n``.

Random numbers are a pure function of their key: ``rand(seed, pixel, sample,
bounce, purpose, n)`` hashes ``(seed, pixel, sample, bounce * 64 + purpose, i)``
for ``i = 0 .. n-1``. ``purpose`` must be below 64.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .vecmath import sincos_quarter

__all__ = [
    "concentric_disk",
    "concentric_disk_pdf",
    "cosine_hemisphere",
    "cosine_hemisphere_pdf",
    "phong_lobe",
    "phong_lobe_pdf",
    "uniform_cone",
    "uniform_cone_pdf",
    "uniform_cone_from_sin2",
    "uniform_cone_pdf_from_sin2",
    "uniform_sphere",
    "uniform_sphere_pdf",
    "uniform_triangle",
    "uniform_triangle_pdf",
    "coordinate_system",
    "to_world",
    "hash_u32",
    "mix32",
    "uniform_from_u32",
    "rand",
]

_F = jnp.float32
_PI = np.float32(np.pi)
_TWO_PI = np.float32(2.0 * np.pi)
_INV_PI = np.float32(1.0 / np.pi)
_INV_TWO_PI = np.float32(0.5 / np.pi)
_INV_FOUR_PI = np.float32(0.25 / np.pi)
_PI_OVER_4 = np.float32(np.pi / 4.0)
_PI_OVER_2 = np.float32(np.pi / 2.0)
_ONE = np.float32(1.0)
_ZERO = np.float32(0.0)
_TINY = np.float32(np.finfo(np.float32).tiny)  # smallest normal float32


def _f32(x):
    return jnp.asarray(x, dtype=_F)


def _safe_sqrt(x):
    return jnp.sqrt(jnp.maximum(x, _ZERO))


def _clamp_u(u):
    """Uniforms as float32, clamped into [0, 1]."""
    return jnp.clip(_f32(u), _ZERO, _ONE)


def _dir_from_cos_sin(cos_t, sin_t, phi):
    return jnp.stack([sin_t * jnp.cos(phi), sin_t * jnp.sin(phi), cos_t])


# --------------------------------------------------------------------------- disk / hemisphere


def concentric_disk(u):
    """Shirley-Chiu concentric map of ``u`` in [0,1)^2 onto the unit disk, ``(2,)``.

    ``a, b = 2u - 1``; if ``|a| > |b|``: ``r = a, phi = pi/4 * b/a`` else
    ``r = b, phi = pi/2 - pi/4 * a/b``; result ``r * (cos phi, sin phi)``.
    Area preserving, so the density is ``1/pi`` (see ``concentric_disk_pdf``).
    """
    u = _clamp_u(u)
    a = np.float32(2.0) * u[0] - _ONE
    b = np.float32(2.0) * u[1] - _ONE
    first = jnp.abs(a) > jnp.abs(b)
    safe_a = jnp.where(a == _ZERO, _ONE, a)
    safe_b = jnp.where(b == _ZERO, _ONE, b)
    r = jnp.where(first, a, b)
    # phi = pi/4 b/a, or pi/2 - pi/4 a/b: one angle t in [-pi/4, pi/4] either way, and
    # (cos, sin)(pi/2 - t) = (sin, cos)(t).
    s, c = sincos_quarter(_PI_OVER_4 * jnp.where(first, b / safe_a, a / safe_b))
    # a == b == 0 gives r == 0: the point is the origin whatever phi is.
    return jnp.stack([r * jnp.where(first, c, s), r * jnp.where(first, s, c)])


def concentric_disk_pdf(p=None):
    """Density of ``concentric_disk`` w.r.t. area: ``1/pi`` inside the unit disk.

    With ``p`` (a ``(2,)`` point) returns ``1/pi`` if ``|p| <= 1`` else ``0``;
    without it returns the constant ``1/pi``.
    """
    if p is None:
        return _f32(_INV_PI)
    p = _f32(p)
    return jnp.where(p[0] * p[0] + p[1] * p[1] <= _ONE, _INV_PI, _ZERO).astype(_F)


def cosine_hemisphere(u):
    """Cosine-weighted direction on the +z hemisphere (Malley: lift ``concentric_disk``).

    ``(x, y) = concentric_disk(u)``, ``z = sqrt(max(0, 1 - x^2 - y^2))``;
    density w.r.t. solid angle ``cos(theta)/pi``.
    """
    d = concentric_disk(u)
    z = _safe_sqrt(_ONE - d[0] * d[0] - d[1] * d[1])
    return jnp.stack([d[0], d[1], z])


def cosine_hemisphere_pdf(cos_theta):
    """``max(cos_theta, 0) / pi`` (solid-angle density of ``cosine_hemisphere``)."""
    return jnp.maximum(_f32(cos_theta), _ZERO) * _INV_PI


# --------------------------------------------------------------------------- Phong lobe


def phong_lobe(u, e):
    """Direction around +z with density ``(e+1)/(2pi) cos^e(alpha)``.

    ``cos(alpha) = u0^(1/(e+1))`` evaluated as ``exp(t)`` with
    ``t = log(u0)/(e+1)``; ``sin^2 = -expm1(t) * (1 + exp(t))`` keeps precision
    for very sharp lobes (e up to 1e6) and ``u0 = 0`` gives ``cos = 0`` (no NaN).
    ``phi = 2 pi u1``. Valid for ``e >= 0``.
    """
    u = _clamp_u(u)
    e = jnp.maximum(_f32(e), _ZERO)
    t = jnp.log(u[0]) / (e + _ONE)  # <= 0, -inf for u0 == 0
    cos_a = jnp.exp(t)
    one_minus_cos = -jnp.expm1(t)
    sin_a = _safe_sqrt(one_minus_cos * (_ONE + cos_a))
    phi = _TWO_PI * u[1]
    return _dir_from_cos_sin(cos_a, jnp.minimum(sin_a, _ONE), phi)


def phong_lobe_pdf(cos_alpha, e):
    """``(e+1)/(2pi) * max(cos_alpha, 0)^e`` (solid-angle density of ``phong_lobe``).

    Evaluated as ``exp(log1p(e) - log(2pi) + e * log(cos))``: no overflow for
    large ``e``, and ``0`` for ``cos <= 0`` (``0^e`` with ``e > 0``).
    For ``e == 0`` and ``cos <= 0`` the result is ``0`` too (hemisphere support).
    """
    c = _f32(cos_alpha)
    e = jnp.maximum(_f32(e), _ZERO)
    pos = c > _ZERO
    safe_c = jnp.where(pos, jnp.minimum(c, _ONE), _ONE)
    log_pdf = jnp.log1p(e) - np.float32(np.log(2.0 * np.pi)) + e * jnp.log(safe_c)
    return jnp.where(pos, jnp.exp(log_pdf), _ZERO).astype(_F)


# --------------------------------------------------------------------------- cones


def _cone_from_one_minus_cos(u, one_minus_cos_max):
    """Uniform direction in the cap ``1 - cos(theta) <= one_minus_cos_max`` around +z."""
    u = _clamp_u(u)
    omc = u[0] * one_minus_cos_max  # 1 - cos(theta), uniform
    cos_t = _ONE - omc
    sin_t = jnp.minimum(_safe_sqrt(omc * (np.float32(2.0) - omc)), _ONE)
    return _dir_from_cos_sin(cos_t, sin_t, _TWO_PI * u[1])


def uniform_cone(u, cos_theta_max):
    """Uniform direction in the spherical cap ``cos(theta) >= cos_theta_max`` around +z.

    ``1 - cos(theta) = u0 * (1 - cos_theta_max)``, ``phi = 2 pi u1``,
    ``sin^2 = omc (2 - omc)`` with ``omc = 1 - cos``. Any ``cos_theta_max`` in
    [-1, 1]. For tiny caps prefer ``uniform_cone_from_sin2``.
    """
    c = jnp.clip(_f32(cos_theta_max), -_ONE, _ONE)
    return _cone_from_one_minus_cos(u, _ONE - c)


def uniform_cone_pdf(cos_theta_max):
    """``1 / (2 pi (1 - cos_theta_max))``; the degenerate cap (cos = 1) gives a large finite value."""
    c = jnp.clip(_f32(cos_theta_max), -_ONE, _ONE)
    return _INV_TWO_PI / jnp.maximum(_ONE - c, _TINY)


def _one_minus_cos_from_sin2(sin2_theta_max):
    s2 = jnp.clip(_f32(sin2_theta_max), _ZERO, _ONE)
    cos_max = _safe_sqrt(_ONE - s2)
    return s2 / (_ONE + cos_max)  # = 1 - cos, exact to float32 rounding even for tiny s2


def uniform_cone_from_sin2(u, sin2_theta_max):
    """As ``uniform_cone`` but the cap is given by ``sin^2(theta_max)`` (cap within the hemisphere).

    ``1 - cos_theta_max = sin2 / (1 + cos_theta_max)``, ``cos_theta_max = sqrt(1 - sin2)``:
    precise for tiny caps (e.g. sin2 = 1e-12, where ``1 - cos`` rounds to 0 in float32).
    """
    return _cone_from_one_minus_cos(u, _one_minus_cos_from_sin2(sin2_theta_max))


def uniform_cone_pdf_from_sin2(sin2_theta_max):
    """``1 / (2 pi (1 - cos_theta_max))`` with ``1 - cos = sin2 / (1 + sqrt(1 - sin2))``."""
    return _INV_TWO_PI / jnp.maximum(_one_minus_cos_from_sin2(sin2_theta_max), _TINY)


# --------------------------------------------------------------------------- sphere / triangle


def uniform_sphere(u):
    """Uniform direction on the unit sphere: ``z = 1 - 2 u0``, ``phi = 2 pi u1``.

    ``sin^2 = 1 - z^2`` is evaluated as ``4 u0 (1 - u0)`` (precise at the poles).
    Density ``1/(4 pi)`` (``uniform_sphere_pdf``).
    """
    u = _clamp_u(u)
    z = _ONE - np.float32(2.0) * u[0]
    r = jnp.minimum(_safe_sqrt(np.float32(4.0) * u[0] * (_ONE - u[0])), _ONE)
    return _dir_from_cos_sin(z, r, _TWO_PI * u[1])


def uniform_sphere_pdf():
    """``1 / (4 pi)``."""
    return _f32(_INV_FOUR_PI)


def uniform_triangle(u):
    """Uniform barycentrics ``(b0, b1)`` (``b2 = 1 - b0 - b1``), Heitz 2019 low-distortion map.

    If ``u0 < u1``: ``b0 = u0/2, b1 = u1 - b0`` else ``b1 = u1/2, b0 = u0 - b1``.
    Density ``2`` w.r.t. ``(b0, b1)`` area, i.e. ``1/area`` on the triangle.
    """
    u = _clamp_u(u)
    lower = u[0] < u[1]
    half0 = np.float32(0.5) * u[0]
    half1 = np.float32(0.5) * u[1]
    b0 = jnp.where(lower, half0, u[0] - half1)
    b1 = jnp.where(lower, u[1] - half0, half1)
    return b0, b1


def uniform_triangle_pdf(area):
    """Area density of ``uniform_triangle`` on a triangle of the given area: ``1/area`` (0-guarded)."""
    return _ONE / jnp.maximum(_f32(area), _TINY)


# --------------------------------------------------------------------------- frames


def coordinate_system(n):
    """Orthonormal ``(t, b)`` with ``(t, b, n)`` right-handed (Duff et al. 2017, branch-free).

    ``s = copysign(1, n_z)``, ``a = -1/(s + n_z)``, ``c = n_x n_y a``:
    ``t = (1 + s n_x^2 a, s c, -s n_x)``, ``b = (c, s + n_y^2 a, -n_y)``.
    ``s + n_z`` never vanishes (``|s + n_z| >= 1``), so even ``n = 0`` is finite.
    """
    n = _f32(n)
    x, y, z = n[0], n[1], n[2]
    s = jnp.copysign(_ONE, z)
    a = -_ONE / (s + z)
    c = x * y * a
    t = jnp.stack([_ONE + s * x * x * a, s * c, -s * x])
    b = jnp.stack([c, s + y * y * a, -y])
    return t, b


def to_world(v_local, n):
    """``v.x t + v.y b + v.z n`` with ``(t, b) = coordinate_system(n)``."""
    v = _f32(v_local)
    n = _f32(n)
    t, b = coordinate_system(n)
    return v[0] * t + v[1] * b + v[2] * n


# --------------------------------------------------------------------------- RNG

_M1 = np.uint32(0xED5AD4BB)
_M2 = np.uint32(0xAC4C1B51)
_M3 = np.uint32(0x31848BAB)
_HASH_INIT = np.uint32(0x9E3779B9)
_U32 = jnp.uint32


def _u32(w):
    """A word as a uint32 array (Python ints taken mod 2**32, signed ints reinterpreted)."""
    if isinstance(w, (int, np.integer)) and not isinstance(w, bool):
        return jnp.asarray(np.uint32(int(w) & 0xFFFFFFFF))
    w = jnp.asarray(w)
    if w.dtype == _U32:
        return w
    return w.astype(_U32)


def mix32(x):
    """Chris Wellons' ``triple32`` integer hash (full avalanche, bijective on uint32)."""
    x = _u32(x)
    x = x ^ (x >> np.uint32(17))
    x = x * _M1
    x = x ^ (x >> np.uint32(11))
    x = x * _M2
    x = x ^ (x >> np.uint32(15))
    x = x * _M3
    x = x ^ (x >> np.uint32(14))
    return x


def hash_u32(*words):
    """Chain hash of uint32 words: ``h = C; for w in words: h = triple32(h ^ w)``.

    ``C = 0x9E3779B9``. Words broadcast against each other (arrays welcome);
    put a seed word first. Returns uint32.
    """
    h = jnp.asarray(_HASH_INIT)
    for w in words:
        h = mix32(h ^ _u32(w))
    return h


def threefry_chain(*words):
    """The same chain as :func:`hash_u32` with JAX's threefry2x32 in place of ``triple32``:
    ``k = key(word0); k = fold_in(k, w)`` for the other words, then 32 random bits. Words
    broadcast against each other. For measuring the counter hash's cost (``rng="threefry"``);
    the renderer's default is :func:`hash_u32`."""
    ws = jnp.broadcast_arrays(*(_u32(w) for w in words))
    shape = ws[0].shape
    flat = [w.reshape(-1) for w in ws]

    def one(*ws1):
        k = jax.random.PRNGKey(0)
        k = jax.random.fold_in(k, ws1[0])
        for w in ws1[1:]:
            k = jax.random.fold_in(k, w)
        return jax.random.bits(k, (), jnp.uint32)

    return jax.vmap(one)(*flat).reshape(shape)


def uniform_from_u32(h):
    """Top 24 bits of ``h`` as a float32 in [0, 1): ``(h >> 8) * 2**-24`` (exact, max ``1 - 2**-24``)."""
    h = _u32(h)
    return (h >> np.uint32(8)).astype(_F) * np.float32(2.0**-24)


def rand(seed, pixel, sample, bounce, purpose, n):
    """``n`` (static int) independent float32 uniforms keyed by the path state, shape ``(n,)``.

    Element ``i`` is ``uniform_from_u32(hash_u32(seed, pixel, sample, bounce*64 + purpose, i))``.
    ``seed, pixel, sample, bounce, purpose`` are scalars (vmap for batches); ``purpose < 64``.
    """
    n = int(n)
    dim = _u32(bounce) * np.uint32(64) + _u32(purpose)
    prefix = hash_u32(seed, pixel, sample, dim)
    i = jnp.arange(n, dtype=_U32)
    return uniform_from_u32(mix32(prefix ^ i))


# ----------------------------------------------------- Owen-scrambled Sobol (rng "sobol")
#
# Burley 2020, "Practical Hash-based Owen Scrambling" (JCGT 9(4)): every (bounce, purpose) of a
# pixel draws the first two Sobol dimensions at a shuffled sample index, both the index shuffle
# and the points Owen-scrambled by hash (the Laine-Karras permutation of the reversed bits, with
# Vegdahl's constants). The first 2^m samples of a pixel are then a (0, m, 2)-net in every pair of
# dimensions, and each point is uniform on [0,1)^2, so any count stays unbiased.

def reverse_bits(x):
    """The 32 bits of a uint32 in reverse order (five swap steps)."""
    x = _u32(x)
    for sh, m in ((1, 0x55555555), (2, 0x33333333), (4, 0x0F0F0F0F), (8, 0x00FF00FF)):
        m = np.uint32(m)
        x = ((x >> np.uint32(sh)) & m) | ((x & m) << np.uint32(sh))
    return (x >> np.uint32(16)) | (x << np.uint32(16))


def _laine_karras(x, seed):
    x = x ^ (x * np.uint32(0x3D20ADEA))
    x = x + seed
    x = x * ((seed >> np.uint32(16)) | np.uint32(1))
    x = x ^ (x * np.uint32(0x05526C56))
    return x ^ (x * np.uint32(0x53A22864))


def owen_scramble(x, seed):
    """Nested uniform (Owen) scramble of ``x`` read as a binary fraction, keyed by ``seed``."""
    return reverse_bits(_laine_karras(reverse_bits(x), _u32(seed)))


def _hash_combine(seed, d: int):
    """Boost's ``hash_combine(seed, d)``, as Burley's reference code derives per-dimension keys."""
    return seed ^ (np.uint32((d + 0x9E3779B9) & 0xFFFFFFFF) + (seed << np.uint32(6)) + (seed >> np.uint32(2)))


def _pascal(x):
    """Bit j of the result is the XOR of the bits k of ``x`` whose positions contain j's
    (Lucas: C(k, j) odd): the second Sobol dimension's matrix, up to the bit reversal."""
    for sh, m in ((1, 0x55555555), (2, 0x33333333), (4, 0x0F0F0F0F), (8, 0x00FF00FF), (16, 0x0000FFFF)):
        x = x ^ ((x >> np.uint32(sh)) & np.uint32(m))
    return x


def sobol2_u32(i):
    """The first two dimensions of the Sobol sequence at index ``i``, as 32-bit fractions."""
    i = _u32(i)
    return reverse_bits(i), reverse_bits(_pascal(i))


def sobol_u32(index, dim_key, n: int):
    """``n`` (1 or 2) scrambled Sobol fractions (uint32, last axis) of sample ``index`` for one
    (pixel, dimension pair) key ``dim_key``. The work is jitted: a pass draws a dozen of them,
    and each draw's ~100 integer operations are traced once per shape instead of at every call
    (0.2-0.3 s of a box scene's 0.5-0.8 s of tracing); integer
    arithmetic, so the bits are the same."""
    return _sobol_u32(_u32(index), _u32(dim_key), n)


@partial(jax.jit, static_argnums=2)
def _sobol_u32(index, dim_key, n: int):
    # the shuffled index owen(index) = reverse(LK(reverse(index)))
    idx = reverse_bits(_laine_karras(reverse_bits(index), dim_key))
    # owen(sobol_0(idx)) = owen(reverse(idx)) = reverse(LK(idx)); likewise for dimension 1
    out = [reverse_bits(_laine_karras(idx, _hash_combine(dim_key, 0)))]
    if n == 2:
        out.append(reverse_bits(_laine_karras(_pascal(idx), _hash_combine(dim_key, 1))))
    elif n != 1:
        raise ValueError("a Sobol draw gives 1 or 2 dimensions")
    return jnp.stack(out, axis=-1)
