"""The renderer's string options: their allowed values, their defaults and the one check;
and the former names of the public API's keywords (:data:`FORMER_KEYWORDS`, :func:`renamed`).

:class:`Execution` groups the options of how a render runs (pool, passes, devices).

Every entry point (:class:`jaxpt.RenderSession`, :func:`jaxpt.render`, the gradient functions,
:func:`jaxpt.converge.convergence`, the pass configuration, the command line's ``choices=``)
takes its allowed values from here and rejects a bad one with :func:`check`, so a bad value
gives the same message wherever it is passed::

    unknown variant 'nope'; expected one of 'regen', 'mask', 'compact', 'sort'

Plain Python (no JAX, no numpy): the command line builds its arguments from this module
without starting JAX.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields, replace
from typing import Literal, get_args

# Options of the public API (render, RenderSession, the gradient functions, the command line).
Variant = Literal["regen", "mask", "compact", "sort"]
# regen: free lanes get fresh samples every iteration (default). mask: the pool is refilled
# only when every lane is done. compact: as mask, plus a stable partition that moves live lanes
# to the front each iteration. sort: as regen, plus lanes sorted by ray-direction octant each
# iteration. All four give the same image bit for bit (keys follow samples).
Rng = Literal["sobol", "hash", "threefry"]
# sobol: Owen-scrambled Sobol points (docs/PERF.md: 16% fewer samples to equal error on the
# seed scene); hash: independent uniforms from a counter hash; threefry: JAX's generator.
Filter = Literal["box", "tent", "gaussian"]
LightSampling = Literal["area", "solid_angle"]
Gradient = Literal["exact", "naive"]  # how camera derivatives are formed (gradient=)
Loop = Literal["while", "scan"]
Reduction = Literal["psum", "ordered"]  # how the devices' images are summed each pass
Wrt = Literal["focus_distance", "fovy", "focal"]  # camera_gradient's parameter; focal: focus_distance
# Options of the pass configuration only (jaxpt.integrator.wavefront.PassConfig).
CameraGradient = Literal["none", "exact", "naive"]
Dropped = Literal["zero", "nan"]  # what a sample the film guard drops writes
Lens = Literal["disk", "rim"]  # camera rays' lens points: the disk, or its rim (aperture derivative)
# Switches read from the environment (JAXPT_EMBREE, JAXPT_PALLAS_BVH) and the benchmarks' on/off.
Switch = Literal["auto", "on", "off"]

CHOICES: dict[str, tuple[str, ...]] = {
    "variant": get_args(Variant),
    "rng": get_args(Rng),
    "filter": get_args(Filter),
    "light_sampling": get_args(LightSampling),
    "gradient": get_args(Gradient),
    "loop": get_args(Loop),
    "reduction": get_args(Reduction),
    "wrt": get_args(Wrt),
    "camera_gradient": get_args(CameraGradient),
    "dropped": get_args(Dropped),
    "lens": get_args(Lens),
    "switch": get_args(Switch),
}

DEFAULTS: dict[str, str] = {
    "variant": "regen",
    "rng": "sobol",
    "filter": "box",  # the seed program's; the gradient functions default to "tent"
    "light_sampling": "area",
    "gradient": "exact",
    "loop": "while",
    "reduction": "psum",
    "camera_gradient": "none",
    "dropped": "zero",
    "lens": "disk",
    "switch": "auto",
}

DEFAULT_VARIANT = DEFAULTS["variant"]
DEFAULT_RNG = DEFAULTS["rng"]
DEFAULT_FILTER = DEFAULTS["filter"]
DEFAULT_LIGHT_SAMPLING = DEFAULTS["light_sampling"]
DEFAULT_GRADIENT = DEFAULTS["gradient"]
DEFAULT_LOOP = DEFAULTS["loop"]
DEFAULT_REDUCTION = DEFAULTS["reduction"]

# Other spellings a switch accepts (an environment variable's 1, 0, true, ...).
_SWITCH_ALIASES = {"1": "on", "true": "on", "yes": "on", "0": "off", "false": "off", "no": "off"}


# Samples per pixel at most: a pixel's sample index is a 32-bit signed integer in the pass
# arithmetic (and a Sobol point index).
MAX_SPP = 2**31 - 1


def check_spp(spp, name: str = "spp") -> int:
    """``spp`` as an int if it lies in [1, :data:`MAX_SPP`], else ``ValueError`` in the words of
    the scene file's ITERATIONS check (``name``: what the message calls it): the one check of
    render's and RenderSession's ``spp`` and the command line's ``--spp``."""
    v = int(spp)
    if not 1 <= v <= MAX_SPP:
        raise ValueError(f"{name} must be an integer in [1, {MAX_SPP}] (a pixel's sample index is a "
                         f"32-bit integer), found {spp}")
    return v


def check(name: str, value, choices: tuple[str, ...] | None = None) -> str:
    """``value`` if it is one of option ``name``'s allowed values (``choices``, default
    ``CHOICES[name]``), else ``ValueError`` naming the option, the value and the allowed ones."""
    allowed = CHOICES[name] if choices is None else choices
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; expected one of {', '.join(map(repr, allowed))}")
    return value


# One name per quantity from the parser on. The former keyword names of the library, by the
# current name: each still works, with a DeprecationWarning (:func:`renamed`). The command
# line's former flags (``--seed``, ``--out``, ``--method``) are aliases of its current ones
# (``--key``, ``--output``, ``--gradient``), and its JSON reports keep the former keys
# (``"seed"``, ``"reference_seed"``, ``"method"``) beside the current ones.
FORMER_KEYWORDS: dict[str, str] = {
    "seed": "key",  # the random seed: an int, or (to render) a JAX PRNG key
    "method": "gradient",  # how camera derivatives are formed: "exact" or "naive"
    "iterations": "spp",  # CameraDesc: the file's ITERATIONS
    "focal": "focus_distance",  # CameraDesc: the file's FOCAL
    "file": "output",  # CameraDesc: the file's FILE, the output image's path
}


def renamed(kw: dict, former: tuple[str, ...], where: str, stacklevel: int = 2) -> dict:
    """``kw`` with each former name in ``former`` (keys of :data:`FORMER_KEYWORDS`) replaced by
    its current one, each with a DeprecationWarning naming ``where``; a former name wins over the
    current one (``dataclasses.replace`` passes every current field along with the caller's
    former name). ``stacklevel`` counts from the caller of ``renamed``."""
    for old in former:
        if old in kw:
            new = FORMER_KEYWORDS[old]
            warnings.warn(f"{where}: {old}= is deprecated; use {new}=", DeprecationWarning,
                          stacklevel=stacklevel + 1)
            kw[new] = kw.pop(old)
    return kw


def switch(name: str, value: str, aliases: dict[str, str] | None = None) -> str:
    """An on/off/auto switch (an environment variable ``name``, say) as ``"auto"``, ``"on"`` or
    ``"off"``: case and spaces ignored, 1/true/yes for on, 0/false/no for off, and ``aliases``
    for more; anything else is a ``ValueError`` from :func:`check` naming ``name``."""
    v = str(value).strip().lower()
    v = {**_SWITCH_ALIASES, **(aliases or {})}.get(v, v)
    return check(name, v, CHOICES["switch"])


@dataclass(frozen=True)
class Execution:
    """How a render runs, as opposed to what it estimates: one value for
    :class:`jaxpt.RenderSession` and :func:`jaxpt.render` (``execution=``), whose fields may
    also be given to them one by one as keywords (``pool_size=4096``). None of them changes the
    estimator: ``pool_size`` and ``variant`` give the same image bit for bit, ``fences`` the
    same up to float rounding, and ``spp_per_pass``, ``devices`` and ``reduction`` the same
    samples and random numbers, summed in another order.

    Args:
      spp_per_pass: samples per cell per pass (default from the image size; with ``devices``,
        per device, chosen so the last pass leaves few devices idle).
      pool_size: lanes in the path pool (default per device), at most the samples of a pass,
        rounded up to a multiple of ``jaxpt.render.LANE_BLOCK`` (32) lanes (the session's
        ``cfg.pool_size`` holds the size used).
      variant: the pool's strategy: ``"regen"`` (path regeneration, default), ``"mask"``
        (refill only when all lanes are done), ``"compact"`` or ``"sort"``.
      devices: ``None`` (one device, the default path), ``"all"``, a count (the first N of
        ``jax.devices()``) or a sequence of devices: each pass runs one sub-pass of
        ``spp_per_pass`` samples per cell on every device and sums the images once (the same
        samples and random numbers as one device; see ``jaxpt.parallel.distributed``).
      reduction: with ``devices``, ``"psum"`` (all-reduce, default) or ``"ordered"`` (gather,
        then add in device order: bit-identical to ``parallel.reference.partitioned_reference``).
      fences: fusion fences (:mod:`jaxpt.kernels.fusion`): each stage's outputs computed once and
        stored instead of recomputed inside every consumer. ``None`` (default): on when the
        pass runs on a CPU (+52-55% samples/s on one core of the test machine, docs/PERF.md),
        off on an accelerator. The image is the same up to float rounding (bit for bit in most
        configurations measured).
    """

    spp_per_pass: int | None = None
    pool_size: int | None = None
    variant: Variant = DEFAULT_VARIANT
    devices: object = None
    reduction: Reduction = DEFAULT_REDUCTION
    fences: bool | None = None

    def __post_init__(self):
        check("variant", self.variant)
        check("reduction", self.reduction)


EXECUTION_FIELDS = tuple(f.name for f in fields(Execution))


def execution(given: Execution | None, keywords: dict, where: str) -> Execution:
    """``given`` (default ``Execution()``) with the fields in ``keywords`` replaced; a keyword
    that is no field of :class:`Execution` is a ``TypeError``, as for any function."""
    unknown = sorted(set(keywords) - set(EXECUTION_FIELDS))
    if unknown:
        raise TypeError(f"{where}() got an unexpected keyword argument {unknown[0]!r}")
    if given is not None and not isinstance(given, Execution):
        raise TypeError(f"{where}(): execution must be a jaxpt.Execution, got {type(given).__name__}")
    base = Execution() if given is None else given
    return replace(base, **keywords) if keywords else base
