"""Scene parameters by name: read every continuous value of a built scene, and replace some.

``parameters(scene)`` returns a flat dict, as Mitsuba's ``mi.traverse`` does::

    material.{i}.rgb        (3,)  RGB              material.{i}.specrgb    (3,)  SPECRGB
    material.{i}.specx      ()    SPECX            material.{i}.refl       ()    REFL
    material.{i}.refr       ()    REFR             material.{i}.ior        ()    REFRIOR
    material.{i}.emittance  ()    EMITTANCE        material.{i}.abscoeff   (3,)  ABSCOEFF
    material.{i}.rsctcoeff  ()    RSCTCOEFF        camera.focus_distance   ()    FOCAL
    camera.fovy             ()    FOVY (degrees)   camera.aperture         ()    APERTURE

``i`` is the file's MATERIAL id; the medium coefficients exist for ``SCATTER 1`` materials
only. Values are in the file's units and meaning. ``replace_parameters(scene, {...})``
returns a new scene with those values; it is differentiable with respect to them, and the
quantities derived from them follow: the lobe weights (from REFL and REFR) and the emitters'
light-selection probabilities (from EMITTANCE and RGB; detached, as every sampling
probability is). What the derivatives cover is in docs/GRADIENTS.md.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .build import luminance
from .scene import Scene

# family -> (shape, Materials field or None for the medium's, what it is)
MATERIAL_FAMILIES = {
    "rgb": ((3,), "rgb"),
    "specrgb": ((3,), "specrgb"),
    "specx": ((), "specex"),
    "refl": ((), "refl"),
    "refr": ((), "refr"),
    "ior": ((), "ior"),
    "emittance": ((), "emittance"),
    "abscoeff": ((3,), None),
    "rsctcoeff": ((), None),
}
CAMERA_FAMILIES = ("focus_distance", "fovy", "aperture")
_MEDIUM_FIELD = {"abscoeff": "sigma_a", "rsctcoeff": "sigma_s"}


def _n_materials(scene: Scene) -> int:
    return int(scene.materials.rgb.shape[0])


def _medium_ids(scene: Scene) -> tuple[int, ...]:
    return () if scene.media is None else tuple(scene.media.medium_ids)


def parameters(scene: Scene) -> dict[str, jax.Array]:
    """Every continuous value of a built scene by a stable name (see the module docstring).

    Returns a dict of JAX arrays: colours of shape (3,), the rest scalars."""
    m = scene.materials
    media_ids = _medium_ids(scene)
    out: dict[str, jax.Array] = {}
    for i in range(_n_materials(scene)):
        for fam, (_, field) in MATERIAL_FAMILIES.items():
            if field is not None:
                out[f"material.{i}.{fam}"] = getattr(m, field)[i]
            elif i in media_ids:
                out[f"material.{i}.{fam}"] = getattr(scene.media, _MEDIUM_FIELD[fam])[i]
    for name in CAMERA_FAMILIES:
        out[f"camera.{name}"] = getattr(scene.camera, name)
    return out


def _parse_name(scene: Scene, name: str):
    """(kind, index, family) of a parameter name; ValueError naming it if it is not one."""
    if not isinstance(name, str):
        raise ValueError(f"parameter names are strings such as 'material.0.rgb', got {name!r}")
    parts = name.split(".")
    if len(parts) == 2 and parts[0] == "camera" and parts[1] in CAMERA_FAMILIES:
        return "camera", None, parts[1]
    if len(parts) == 3 and parts[0] == "material" and parts[2] in MATERIAL_FAMILIES:
        try:
            i = int(parts[1])
        except ValueError:
            i = -1
        n = _n_materials(scene)
        if not 0 <= i < n or str(i) != parts[1]:
            raise ValueError(f"unknown parameter {name!r}: the scene has MATERIAL 0..{n - 1}")
        if MATERIAL_FAMILIES[parts[2]][1] is None and i not in _medium_ids(scene):
            raise ValueError(f"parameter {name!r}: MATERIAL {i} is not a medium (SCATTER 0), so its "
                             f"{parts[2].upper()} has no effect; media: {list(_medium_ids(scene))}")
        return "material", i, parts[2]
    raise ValueError(
        f"unknown parameter {name!r}; expected 'material.<id>.<{'|'.join(MATERIAL_FAMILIES)}>' or "
        f"'camera.<{'|'.join(CAMERA_FAMILIES)}>' (jaxpt.parameters(scene) lists them)")


def _concrete(x) -> np.ndarray | None:
    """``x`` as numpy when it is a concrete value, None while it is traced."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _check_value(scene: Scene, name: str, kind, i, fam, v):
    """Range checks that can be made on concrete values (a traced value is taken as given)."""
    c = _concrete(v)
    if c is None:
        return
    if not np.all(np.isfinite(c)):
        raise ValueError(f"parameter {name!r}: value {c} is not finite")
    if fam != "ior" and np.any(c < 0):  # every other family is non-negative
        raise ValueError(f"parameter {name!r}: value {c} is negative")
    if fam in ("refl", "refr") and np.any(c > 1):
        raise ValueError(f"parameter {name!r}: value {c} is outside [0, 1]")
    if fam == "ior" and np.any(c <= 0):
        raise ValueError(f"parameter {name!r}: value {c} must be positive")
    if fam == "fovy" and np.any(c >= 90):
        raise ValueError(f"parameter {name!r}: value {c} must be below 90 degrees (a half-angle)")
    if fam == "specx":
        old = _concrete(scene.materials.specex[i])
        if old is not None and (float(old) > 0) != (float(c) > 0):
            raise ValueError(f"parameter {name!r}: SPECX 0 is a mirror and SPECX > 0 a Phong lobe, "
                             "different lobes; a value must stay on its side of 0 (rebuild the scene "
                             "from an edited description to change the lobe)")
    if kind == "camera" and fam == "aperture" and not scene.features.thin_lens:
        raise ValueError(f"parameter {name!r}: the scene was built as a pinhole (APERTURE 0 or FOCAL 0), "
                         "so it has no lens to change; build it with APERTURE > 0 and FOCAL > 0")


def replace_parameters(scene: Scene, values: dict) -> Scene:
    """A new scene with the named parameters replaced (names as :func:`parameters` gives).

    Differentiable with respect to the values. Lobe weights and the emitters'
    light-selection probabilities are recomputed from the new values. Raises ``ValueError``
    naming the parameter for an unknown name, a wrong shape or (for concrete values) a value
    out of range."""
    dt = scene.camera.eye.dtype
    mats = scene.materials
    media = scene.media
    cam_vals = {}
    lobes_changed = set()
    power_changed = False
    emitting = None
    for name, value in values.items():
        kind, i, fam = _parse_name(scene, name)
        shape = () if kind == "camera" else MATERIAL_FAMILIES[fam][0]
        v = jnp.asarray(value)
        if v.shape != shape:
            raise ValueError(f"parameter {name!r}: expected shape {shape}, got {tuple(v.shape)}")
        if not jnp.issubdtype(v.dtype, jnp.floating) and not jnp.issubdtype(v.dtype, jnp.integer):
            raise ValueError(f"parameter {name!r}: expected a real number, got dtype {v.dtype}")
        v = v.astype(dt)
        _check_value(scene, name, kind, i, fam, v)
        if kind == "camera":
            cam_vals[fam] = v
            continue
        field = MATERIAL_FAMILIES[fam][1]
        if field is None:
            mf = _MEDIUM_FIELD[fam]
            media = dataclasses.replace(media, **{mf: getattr(media, mf).at[i].set(v)})
            continue
        mats = dataclasses.replace(mats, **{field: getattr(mats, field).at[i].set(v)})
        if fam in ("refl", "refr"):
            lobes_changed.add(i)
        if fam in ("rgb", "emittance"):
            if emitting is None:
                emitting = _emitting_materials(scene)
            power_changed = power_changed or i in emitting
    features = scene.features
    if lobes_changed:
        mats = _lobe_weights(scene, mats, sorted(lobes_changed))
        features = dataclasses.replace(features, lobes=tuple(sorted(
            set(features.lobes) | _lobes_of(scene, mats, sorted(lobes_changed)))))
    out = dataclasses.replace(scene, materials=mats, media=media, features=features)
    if cam_vals:
        out = dataclasses.replace(out, camera=dataclasses.replace(scene.camera, **cam_vals))
    if power_changed:
        out = _light_selection(out)
    return out


def _lobe_weights(scene: Scene, mats, ids):
    """The contract's mixture weights of materials ``ids`` from their REFL and REFR (zeros at an
    index-matched medium boundary, which has no lobes)."""
    matched = scene.media.matched if scene.media is not None else None
    w_d, w_m, w_g = mats.w_diffuse, mats.w_mirror, mats.w_glass
    for i in ids:
        refl, refr = mats.refl[i], mats.refr[i]
        on = 1.0 if matched is None else jnp.where(matched[i], 0.0, 1.0).astype(refl.dtype)
        w_g = w_g.at[i].set(on * refr)
        w_m = w_m.at[i].set(on * (1.0 - refr) * refl)
        w_d = w_d.at[i].set(on * (1.0 - refr) * (1.0 - refl))
    return dataclasses.replace(mats, w_diffuse=w_d, w_mirror=w_m, w_glass=w_g)


def _lobes_of(scene: Scene, mats, ids) -> set[str]:
    """The lobes materials ``ids`` may pick with their new weights: the compiled program must
    hold them (a lobe the built scene lacked is added; a traced weight may be any)."""
    out = set()
    matched = None if scene.media is None else _concrete(scene.media.matched)
    for i in ids:
        if matched is not None and matched[i]:
            continue
        ws = [_concrete(w[i]) for w in (mats.w_diffuse, mats.w_mirror, mats.w_glass)]
        spec = _concrete(mats.specex[i])
        on = [w is None or float(w) > 0 for w in ws]
        if on[0]:
            out.add("diffuse")
        if on[1]:
            kind = None if spec is None else ("mirror" if float(spec) == 0 else "glossy")
            out.update(("mirror", "glossy") if kind is None else (kind,))
        if on[2]:
            out.add("glass")
    return out


def _emitting_materials(scene: Scene) -> set[int]:
    """Material ids of the primitives in the light-selection table (static structure)."""
    out = set()
    for shapes in (scene.cubes, scene.spheres, scene.meshes):
        if shapes is None:
            continue
        mat, pmf = _concrete(shapes.material), _concrete(shapes.emit_pmf)
        if mat is None or pmf is None:  # traced: assume any material may emit
            return set(range(_n_materials(scene)))
        out.update(int(x) for x in np.unique(mat[pmf > 0]))
    return out


def _light_selection(scene: Scene) -> Scene:
    """Recompute the emitters' pick probabilities (by power: EMITTANCE x luminance(RGB) x
    area) after a change of emission. Detached: they are sampling probabilities. The set of
    emitters is the built scene's (a primitive that did not emit stays out of the table and
    its light is found by BSDF sampling alone, with MIS weight 1)."""
    if scene.emitters is None:
        return scene
    mats = jax.lax.stop_gradient(scene.materials)
    radiant = mats.emittance * luminance(mats.rgb)
    parts = {}
    for name in ("cubes", "spheres", "meshes"):
        sh = getattr(scene, name)
        if sh is not None:
            member = sh.emit_pmf > 0
            parts[name] = jnp.where(member, radiant[sh.material] / sh.inv_area, 0.0)
    total = sum(jnp.sum(p) for p in parts.values())
    safe = jnp.where(total > 0, total, 1.0)
    updates = {name: dataclasses.replace(getattr(scene, name), emit_pmf=p / safe)
               for name, p in parts.items()}
    em = scene.emitters
    row_power = jnp.zeros(em.kind.shape, radiant.dtype)
    for k, name in enumerate(("cubes", "spheres", "meshes")):
        if name in parts:
            p = parts[name]
            row_power = jnp.where(em.kind == k, p[jnp.clip(em.prim, 0, p.shape[0] - 1)], row_power)
    cdf = jnp.cumsum(row_power) / safe
    cdf = cdf.at[-1].set(1.0)
    return dataclasses.replace(scene, emitters=dataclasses.replace(em, cdf=cdf), **updates)
