"""Device-side scene types: pytrees of arrays plus a static, hashable ``Features``.

``build.build_scene`` is the only producer. Array fields are leaves (traced, differentiable,
shared across frames); fields marked ``static`` are hashed into the compiled program.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax


def static_field(**kw):
    return field(metadata={"static": True}, **kw)


def pytree_dataclass(cls):
    """Frozen dataclass registered as a pytree; fields with ``static`` metadata are aux data."""
    cls = dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static")]
    data = [f.name for f in fields if not f.metadata.get("static")]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


@dataclass(frozen=True)
class Features:
    """What a scene uses; kernels branch on this in Python, so absent parts are never traced.

    kinds: primitive kinds present ("cube", "sphere", "mesh"). lobes: material lobes present
    ("diffuse", "mirror", "glossy", "glass"). emitters: emitter kinds ("cube", "sphere", "mesh").
    thin_lens: APERTURE > 0 and FOCAL > 0. media: some object has a ``SCATTER 1`` material
    (only then is the medium code of ``jaxpt.kernels.media`` traced).
    """

    kinds: tuple[str, ...] = ()
    lobes: tuple[str, ...] = ()
    emitters: tuple[str, ...] = ()
    thin_lens: bool = False
    media: bool = False

    def names(self) -> tuple[str, ...]:
        out = [f"shape:{k}" for k in self.kinds] + [f"lobe:{lobe}" for lobe in self.lobes]
        out += [f"emitter:{e}" for e in self.emitters]
        if self.thin_lens:
            out.append("thin_lens")
        if self.media:
            out.append("media")
        return tuple(sorted(out))


@pytree_dataclass
class Camera:
    """Derived camera. Vectors (3,); fovy in degrees, focus_distance and aperture scalars."""

    eye: jax.Array
    forward: jax.Array
    right: jax.Array
    up: jax.Array
    fovy: jax.Array
    focus_distance: jax.Array
    aperture: jax.Array
    width: int = static_field()
    height: int = static_field()


@pytree_dataclass
class Shapes:
    """Transformed unit primitives of one kind (structure of arrays, N of them).

    to_world (N,3,4) object-to-world affine [L | T]; to_object (N,3,4) its inverse;
    normal_mat (N,3,3) inverse transpose of L; material (N,) int32;
    emit_pmf (N,) probability that light sampling picks this primitive (0: not an emitter);
    inv_area (N,) 1 / world surface area; face_area (N,6) a cube's world face areas in the order
    +x, -x, +y, -y, +z, -z (zeros for spheres); world (N,6) the primitive in world space: a cube's
    box ``[lo, hi]``, a sphere's centre and radius ``[c, r, r, r]``; axis_aligned (static,
    one bool per primitive): a cube whose image is the box ``world`` (rotated by multiples of
    90 degrees), a sphere scaled uniformly, in every frame: these are tested in world space,
    without mapping the ray to object space.
    """

    to_world: jax.Array
    to_object: jax.Array
    normal_mat: jax.Array
    material: jax.Array
    emit_pmf: jax.Array
    inv_area: jax.Array
    face_area: jax.Array
    world: jax.Array
    axis_aligned: tuple[bool, ...] = static_field(default=())


@pytree_dataclass
class Meshes:
    """All mesh triangles of a frame, in world space, in one BVH (F triangles, BVH order).

    nodes: BVH arrays (jaxpt.kernels.bvh.BVHNodes); tris: corners v0, v1, v2 (F,3) each;
    normals (F,3,3) per-corner unit shading normals or None; material (F,) int32;
    emit_pmf (F,) light-sampling pick probability per triangle; inv_area (F,).
    """

    nodes: object
    tris: object
    normals: jax.Array | None
    material: jax.Array
    emit_pmf: jax.Array
    inv_area: jax.Array


@pytree_dataclass
class Materials:
    """Per-material arrays (M of them): rgb (M,3), specex (M,) SPECX, specrgb (M,3),
    w_diffuse / w_mirror / w_glass (M,) lobe weights (derived from refl and refr), ior (M,),
    emittance (M,) EMITTANCE, refl / refr (M,) the file's REFL and REFR.
    The emitted radiance ``EMITTANCE * RGB`` is formed in the kernels so that derivatives
    with respect to RGB include its emission. Change values with
    :func:`jaxpt.replace_parameters`, which keeps the derived weights in step."""

    rgb: jax.Array
    specex: jax.Array
    specrgb: jax.Array
    w_diffuse: jax.Array
    w_mirror: jax.Array
    w_glass: jax.Array
    ior: jax.Array
    emittance: jax.Array
    refl: jax.Array | None = None
    refr: jax.Array | None = None

    def emission(self, mid):
        """Emitted radiance (3,) of material ``mid`` (any leading shape of ``mid``)."""
        return self.emittance[mid][..., None] * self.rgb[mid]


@pytree_dataclass
class Emitters:
    """Light-sampling table over all emissive primitives (E of them), cube ones first.

    kind (E,) int32 (0 cube, 1 sphere, 2 mesh triangle); prim (E,) index into that kind's
    arrays (for meshes: the triangle in BVH order);
    cdf (E,) cumulative pick probabilities (by power); center (E,3), radius (E,) (spheres).
    A cube's face is picked per shading point among the faces it can see (``Shapes.face_area``).
    single (static): (kind, prim) of the only emitter, or None when there are several; with one
    emitter, light sampling and its pdf use constant indices (no search, no per-lane gathers).
    """

    kind: jax.Array
    prim: jax.Array
    cdf: jax.Array
    center: jax.Array
    radius: jax.Array
    single: tuple[int, int] | None = static_field(default=None)


@pytree_dataclass
class Media:
    """Homogeneous media of ``SCATTER 1`` materials and where each boundary leads (M materials).

    sigma_a (M,3) absorption, sigma_s (M,) scattering per unit length (0 where SCATTER is 0);
    is_medium (M,) SCATTER 1; matched (M,) SCATTER 1 with REFR 0: an index-matched, otherwise
    invisible boundary; camera () int32 medium (material id, -1 none) the eye is in;
    outer_cube / outer_sphere / outer_mesh (N,) int32 per primitive (mesh: per triangle, BVH
    order; None when absent): the medium a ray is in after leaving that primitive's inside.
    shadow_steps (static): surfaces a shadow ray may pass through (index-matched boundaries)
    plus one. medium_ids (static): the material ids with SCATTER 1.
    """

    sigma_a: jax.Array
    sigma_s: jax.Array
    is_medium: jax.Array
    matched: jax.Array
    camera: jax.Array
    outer_cube: jax.Array | None
    outer_sphere: jax.Array | None
    outer_mesh: jax.Array | None
    shadow_steps: int = static_field(default=1)
    medium_ids: tuple[int, ...] = static_field(default=())


@pytree_dataclass
class Scene:
    """One built frame: what the kernels see. ``cubes``/``spheres``/``emitters`` are None
    when absent; ``depth`` is the default DEPTH of the file (static); ``media`` is None unless
    ``features.media``."""

    camera: Camera
    materials: Materials
    cubes: Shapes | None
    spheres: Shapes | None
    meshes: Meshes | None
    emitters: Emitters | None
    features: Features = static_field()
    depth: int = static_field(default=8)
    media: Media | None = None
