"""Mitsuba 3 as the peer renderer: translate a jaxpt scene, render it and measure it like jaxpt.

Mitsuba is an optional benchmark dependency, never a runtime one: it is imported only inside the
functions that render (``jaxpt bench`` uses them when ``mitsuba`` is importable), and the
translation itself is plain Python.

    pip install mitsuba          # optional, for this benchmark only (not a jaxpt dependency)
    python examples/compare_mitsuba.py scenes/cornell.txt --resolution 200x200 \\
        --reference REF.exr --spp 1,2,4,8,16,32,64 [--json] [--plot out.png --overlay jaxpt.json ...]

The scene description (``jaxpt.load_scene``) is translated into a Mitsuba scene dict
(:func:`scene_dict`): unit cube / diameter-1 sphere as Mitsuba's ``cube`` (scaled by 0.5) and
``sphere`` (radius 0.5), transforms ``T * Rx * Ry * Rz * S``, the lobe mixture as nested
``blendbsdf`` of ``diffuse`` / ``conductor`` (mirror) / ``roughconductor`` (glossy) /
``dielectric`` (glass), area emitters of radiance ``EMITTANCE * RGB``, a perspective camera with
full ``fov = 2 * FOVY`` on the y axis (``thinlens`` with APERTURE/FOCAL), a box pixel filter and
the ``path`` integrator with ``max_depth = DEPTH``. Approximations are listed in the report's
``notes``: Mitsuba has no normalized Phong lobe, so ``SPECEX = e > 0`` becomes a Beckmann
``roughconductor`` with ``alpha = sqrt(2 / (4 e + 2))`` (the same width near the mirror
direction: the half vector turns half as far as the reflected direction); a non-uniformly scaled
sphere becomes a tessellated ellipsoid (an .obj written to a temporary folder).

Media (``SCATTER 1``): the ``volpath`` integrator, a ``homogeneous`` medium (``sigma_t = ABSCOEFF +
RSCTCOEFF`` per channel, ``albedo = RSCTCOEFF / sigma_t``, isotropic phase) as the object's
``interior``, and as the ``exterior`` of the objects (and the sensor) that jaxpt places inside it
(``jaxpt.build.medium_layout``: the innermost medium object that contains the object's centre).
An index-matched boundary (``REFR 0``) is a ``null`` BSDF; a glass boundary the ``dielectric``.
Two conventions differ (both in the notes): jaxpt counts an index-matched crossing as a segment
toward ``DEPTH`` and Mitsuba does not, and Mitsuba samples free paths in one channel per path where
jaxpt uses spectral MIS (both unbiased). Mitsuba 3.9.1's volpath loses about 2% of the light when a
null boundary lies 0.05 from other surfaces, even with no medium inside; its path integrator does
not (docs/CONVERGENCE.md, "Media against Mitsuba"). So a disagreement there is not a check of jaxpt.

Timing: Mitsuba renders the spp increments between the points (seed = point index) and the
images are averaged with spp weights (exact for a box filter), so ``seconds`` are cumulative like
jaxpt's. A warm-up run of the same increments comes first; its time, less the measured time of
the same work, is reported as ``compile_seconds`` (JIT compilation and first calls).

Variant: ``llvm_ad_rgb`` (vectorised, needs libLLVM; drjit 1.5 needs LLVM >= 16 or so: on Debian
12 ``apt-get install libllvm19`` and ``DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1``).
Whether it works is probed in a child process (a broken LLVM aborts the process); otherwise
``scalar_rgb`` is used, which validates the translation but is far slower (noted in the output).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..build import medium_layout, object_to_world
from ..converge import (REFERENCE_SPP_FACTOR, check_plot_available, desc_for, first_below, fit_slope,
                        format_report, load_reference, parse_spp_points, plot_convergence, point_metrics)
from .. import options
from ..io.description import MaterialDesc, SceneDesc
from ..io.scene_file import load_scene

# ---------------------------------------------------------------------------------------------
# Translation (plain Python dicts; Mitsuba itself is imported only to render)
# ---------------------------------------------------------------------------------------------


def _affine4(m34) -> list[list[float]]:
    m = np.eye(4)
    m[:3, :] = m34
    return m.tolist()


def _rgb(v) -> dict:
    return {"type": "rgb", "value": [float(c) for c in v]}


def phong_to_beckmann(e: float) -> float:
    """Beckmann roughness of about the same angular width as a normalized Phong lobe of exponent
    ``e`` around the mirror direction (``exp(-2 e theta_h^2)`` against ``exp(-theta_h^2/a^2)``)."""
    return math.sqrt(2.0 / (4.0 * e + 2.0))


def material_bsdf(m: MaterialDesc, notes: set[str]) -> dict:
    """The lobe mixture of one material as a Mitsuba BSDF dict (nested ``blendbsdf``)."""
    w_d, w_m, w_g = m.lobe_weights
    lobes = []
    if w_d > 0:
        lobes.append((w_d, {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _rgb(m.rgb)}}))
    if w_m > 0:
        if m.specex == 0:
            lobe = {"type": "conductor", "material": "none", "specular_reflectance": _rgb(m.specrgb)}
        else:
            a = phong_to_beckmann(m.specex)
            lobe = {"type": "roughconductor", "material": "none", "distribution": "beckmann",
                    "alpha": a, "specular_reflectance": _rgb(m.specrgb)}
            notes.add(f"normalized Phong (SPECEX {m.specex:g}) approximated by a Beckmann roughconductor, "
                      f"alpha {a:.3f}")
        lobes.append((w_m, {"type": "twosided", "bsdf": lobe}))
    if w_g > 0:
        lobes.append((w_g, {"type": "dielectric", "int_ior": float(m.ior), "ext_ior": 1.0,
                            "specular_reflectance": _rgb(m.specrgb),
                            "specular_transmittance": _rgb(m.specrgb)}))
    if not lobes:  # all weights zero cannot happen (they sum to 1), but stay safe
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _rgb((0, 0, 0))}}

    def mix(items):
        if len(items) == 1:
            return items[0][1]
        total = sum(w for w, _ in items)
        rest = sum(w for w, _ in items[1:])
        return {"type": "blendbsdf", "weight": rest / total, "bsdf_0": items[0][1], "bsdf_1": mix(items[1:])}

    return mix(lobes)


MEDIA_NOTES = (
    "media: Mitsuba's volpath, homogeneous media with an isotropic phase function; boundaries "
    "with SCATTER 1 and REFR 0 are null BSDFs",
    "media: jaxpt counts an index-matched boundary crossing as a segment toward DEPTH, Mitsuba's "
    "volpath does not (null BSDF), so at a small DEPTH Mitsuba's paths through such objects run longer",
    "media: Mitsuba's volpath samples free paths in one channel per path (no spectral MIS): "
    "unbiased, noisier in strongly chromatic media",
)


MIN_EXTINCTION = 1e-6  # relative floor of a channel's extinction in the Mitsuba medium


def medium_dict(m: MaterialDesc) -> dict:
    """A ``SCATTER 1`` material's inside as a Mitsuba ``homogeneous`` medium: ``sigma_t =
    sigma_a + sigma_s`` per channel, ``albedo = sigma_s / sigma_t`` (0 where ``sigma_t`` is 0).
    Mitsuba's RGB values must lie in [0, 1], so ``sigma_t`` is given as ``sigma_t / max`` with
    ``scale = max``. Mitsuba's volpath returns NaN when one channel's extinction is 0 and another's
    is not, so such a channel gets ``MIN_EXTINCTION * max`` (a transmittance off by a relative
    ``1e-6 * max * distance``)."""
    st = [float(a) + float(m.rsctcoeff) for a in m.abscoeff]
    top = max(st)
    if top > 0:
        st = [max(x, MIN_EXTINCTION * top) for x in st]
    albedo = [float(m.rsctcoeff) / x if x > 0 else 0.0 for x in st]
    scale = top if top > 0 else 1.0
    return {"type": "homogeneous", "sigma_t": _rgb([x / scale for x in st]), "scale": scale,
            "albedo": _rgb(albedo), "phase": {"type": "isotropic"}}


def _ellipsoid_obj(path: Path, n_th: int = 96, n_ph: int = 192) -> Path:
    """A diameter-1 UV sphere with vertex normals (for non-uniformly scaled spheres)."""
    lines = []
    for i in range(n_th + 1):
        th = math.pi * i / n_th
        for j in range(n_ph):
            ph = 2 * math.pi * j / n_ph
            x, y, z = math.sin(th) * math.cos(ph), math.cos(th), math.sin(th) * math.sin(ph)
            lines.append(f"v {0.5 * x:.7f} {0.5 * y:.7f} {0.5 * z:.7f}")
            lines.append(f"vn {x:.7f} {y:.7f} {z:.7f}")
    for i in range(n_th):
        for j in range(n_ph):
            a = i * n_ph + j + 1
            b = i * n_ph + (j + 1) % n_ph + 1
            c, d = a + n_ph, b + n_ph
            lines.append(f"f {a}//{a} {c}//{c} {d}//{d}")
            lines.append(f"f {a}//{a} {d}//{d} {b}//{b}")
    path.write_text("\n".join(lines) + "\n")
    return path


def scene_dict(desc: SceneDesc, frame: int = 0, *, tmpdir: str | None = None,
               sampler: str = "independent") -> tuple[dict, list[str]]:
    """Translate frame ``frame`` of a scene description; returns (Mitsuba scene dict, notes).
    ``sampler``: Mitsuba's sampler plugin (``independent``, its default, or e.g. ``ldsampler``)."""
    notes: set[str] = set()
    cam = desc.camera
    cf = cam.frame(frame)
    eye = np.asarray(cf.eye, np.float64)
    target = eye + np.asarray(cf.view, np.float64)
    film = {"type": "hdrfilm", "width": cam.width, "height": cam.height, "rfilter": {"type": "box"},
            "pixel_format": "rgb", "component_format": "float32"}
    sensor = {"type": "perspective", "fov": 2.0 * cam.fovy, "fov_axis": "y",
              "to_world": {"type": "look_at_placeholder", "origin": eye.tolist(), "target": target.tolist(),
                           "up": list(cf.up)},
              "film": film, "sampler": {"type": sampler, "sample_count": 1}}
    if cam.aperture > 0 and cam.focus_distance > 0:
        sensor.update(type="thinlens", aperture_radius=float(cam.aperture),
                      focus_distance=float(cam.focus_distance))
    has_media = any(desc.materials[o.material].scatter == 1.0 for o in desc.objects)
    integrator = "volpath" if has_media else "path"
    d = {"type": "scene", "integrator": {"type": integrator, "max_depth": int(cam.depth)}, "sensor": sensor}
    if has_media:
        outer, cam_medium = medium_layout(desc, frame)
        if cam_medium >= 0:
            sensor["medium"] = medium_dict(desc.materials[cam_medium])
        notes.update(MEDIA_NOTES)
    ellipsoid = None
    for i, o in enumerate(desc.objects):
        m = desc.materials[o.material]
        t = object_to_world(o.frame(frame))
        lin = t[:, :3]
        if o.kind == "cube":
            s = np.diag([0.5, 0.5, 0.5, 1.0])
            shape = {"type": "cube", "to_world": (np.asarray(_affine4(t)) @ s).tolist()}
        elif o.kind == "sphere":
            sv = np.linalg.svd(lin, compute_uv=False)
            if np.allclose(sv, sv[0], rtol=1e-6):
                shape = {"type": "sphere", "center": t[:, 3].tolist(), "radius": 0.5 * float(sv[0])}
            else:
                if ellipsoid is None:
                    folder = Path(tmpdir or tempfile.mkdtemp(prefix="jaxpt_mi_"))
                    ellipsoid = _ellipsoid_obj(folder / "unit_sphere.obj")
                shape = {"type": "obj", "filename": str(ellipsoid), "to_world": _affine4(t),
                         "face_normals": False}
                notes.add("non-uniformly scaled spheres rendered as tessellated ellipsoids (96x192)")
        elif o.kind == "mesh":
            shape = {"type": "obj", "filename": str(o.mesh), "to_world": _affine4(t)}
        else:
            raise ValueError(f"OBJECT {i}: unknown kind {o.kind!r}")
        if m.scatter == 1.0 and m.refr == 0.0:  # index-matched boundary: no lobes at all
            shape["bsdf"] = {"type": "null"}
        else:
            shape["bsdf"] = material_bsdf(m, notes)
            if m.scatter == 1.0 and 0.0 < m.refr < 1.0:
                notes.add("a medium boundary with 0 < REFR < 1: its lobes mixed as on any surface")
        if has_media:
            if m.scatter == 1.0:
                shape["interior"] = medium_dict(m)
            if outer.get(i, -1) >= 0:
                shape["exterior"] = medium_dict(desc.materials[outer[i]])
        if m.is_emitter:
            shape["emitter"] = {"type": "area", "radiance": _rgb([m.emittance * c for c in m.rgb])}
        d[f"object_{i}"] = shape
    return d, sorted(notes)


def _realise(mi, d):
    """Replace the plain-list transforms with Mitsuba transforms (needs a variant set)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            if v.get("type") == "look_at_placeholder":
                out[k] = mi.ScalarTransform4f().look_at(origin=v["origin"], target=v["target"], up=v["up"])
                continue
            out[k] = _realise(mi, v)
        elif k == "to_world" and isinstance(v, list):
            out[k] = mi.ScalarTransform4f(v)
        else:
            out[k] = v
    return out


# ---------------------------------------------------------------------------------------------
# Rendering and measuring
# ---------------------------------------------------------------------------------------------

_PROBE = ("import mitsuba as mi, numpy as np; mi.set_variant({v!r}); "
          "s = mi.load_dict(mi.cornell_box()); img = np.asarray(mi.render(s, spp=1)); "
          "assert np.isfinite(img).all(); print('ok')")


def pick_variant(preferred: str) -> tuple[str, list[str]]:
    """``preferred`` if a tiny render works in a child process, else ``scalar_rgb``."""
    if preferred == "scalar_rgb":
        return preferred, []
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE.format(v=preferred)], capture_output=True, text=True,
                           timeout=300)
        if r.returncode == 0 and "ok" in r.stdout:
            return preferred, []
        why = (r.stderr.strip().splitlines() or [f"exit status {r.returncode}"])[0][:160]
    except subprocess.TimeoutExpired:
        why = "the probe timed out"
    return "scalar_rgb", [f"{preferred} failed ({why}); fell back to scalar_rgb (slow: validates the "
                          "translation, its timings are not Mitsuba's speed; try DRJIT_LIBLLVM_PATH)"]


def render_mitsuba(scene, spp_increments, seed0: int):
    """Render each increment with its own seed; returns (images, seconds per increment)."""
    import mitsuba as mi

    imgs, secs = [], []
    for i, n in enumerate(spp_increments):
        t0 = time.perf_counter()
        img = mi.render(scene, spp=int(n), seed=seed0 + i)
        arr = np.array(img, dtype=np.float64)  # forces evaluation
        secs.append(time.perf_counter() - t0)
        imgs.append(arr[..., :3])
    return imgs, secs


def mitsuba_available() -> bool:
    """Whether ``mitsuba`` can be imported (without importing it)."""
    import importlib.util

    return importlib.util.find_spec("mitsuba") is not None


def default_variant(device: str) -> str:
    """The Mitsuba variant that runs on the same kind of device as jaxpt."""
    return "llvm_ad_rgb" if device == "cpu" else "cuda_ad_rgb"


def load_peer_scene(desc: SceneDesc, variant: str, sampler: str = "independent"):
    """Set ``variant`` and load the translated scene; returns (mitsuba scene, notes)."""
    import mitsuba as mi

    mi.set_variant(variant)
    d, notes = scene_dict(desc, sampler=sampler)
    return mi.load_dict(_realise(mi, d)), notes


def peer_throughput(mi_scene, *, width: int, height: int, spp: int, repeats: int = 2) -> dict:
    """Samples/s of ``mi.render`` at ``spp`` (one warm-up render first, then the best of
    ``repeats`` timed renders, each forced to finish by reading the image back)."""
    render_mitsuba(mi_scene, [spp], seed0=99)
    secs = min(render_mitsuba(mi_scene, [spp], seed0=100 + r)[1][0] for r in range(repeats))
    return {"spp": spp, "render_seconds": secs, "samples_per_second": width * height * spp / secs}


def peer_time_to_error(mi_scene, reference, *, increment: int, target=1e-2, max_seconds=120.0) -> dict:
    """Seconds of Mitsuba rendering until relMSE <= target, rendering ``increment`` spp at a
    time (each with its own seed, averaged with spp weights, exact for the box filter); the
    increment's kernel is compiled by a warm-up render that is not counted. The points are
    read as jaxpt's are (``jaxpt.converge.first_below``)."""
    render_mitsuba(mi_scene, [increment], seed0=50_000)

    def points():
        acc = np.zeros(reference.shape, np.float64)
        spp, secs = 0, 0.0
        for i in itertools.count():
            (img,), (dt,) = render_mitsuba(mi_scene, [increment], seed0=i)
            acc += img * increment
            spp += increment
            secs += dt
            yield spp, secs, acc / spp

    return first_below(points(), reference, target, max_seconds)


def mitsuba_convergence(scene_path, *, spp_points, reference=None, key=0, resolution=None, depth=None,
                        variant="llvm_ad_rgb", time_budget=None, threads=None, progress=None,
                        seed=None) -> dict:
    """The jaxpt ``convergence`` report, measured with Mitsuba 3 on the translated scene; ``key``
    (an int, ``seed=``: its deprecated former name) picks Mitsuba's seeds."""
    if seed is not None:
        key = options.renamed({"seed": seed}, ("seed",), "mitsuba_convergence")["key"]
    desc, _ = desc_for(scene_path, resolution, depth)
    w, h = desc.camera.width, desc.camera.height
    variant, notes = pick_variant(variant)
    import mitsuba as mi

    mi.set_variant(variant)
    if threads:
        import drjit as dr

        dr.set_thread_count(int(threads))
    d, tnotes = scene_dict(desc)
    notes += tnotes
    t0 = time.perf_counter()
    scene = mi.load_dict(_realise(mi, d))
    load_s = time.perf_counter() - t0

    pts = list(spp_points)
    incs = [b - a for a, b in zip([0] + pts[:-1], pts, strict=True)]
    ref_key = ref_spp = ref_seconds = None
    if reference is not None:
        ref, ref_label = load_reference(reference, w, h)

    # Warm-up: the same increments once (JIT compilation, kernel caches, first calls).
    t0 = time.perf_counter()
    _, warm_secs = render_mitsuba(scene, incs, seed0=10_000 + key * 1000)
    warm_total = time.perf_counter() - t0

    if reference is None:
        ref_spp = REFERENCE_SPP_FACTOR * pts[-1]
        ref_key = 20_000 + key
        t0 = time.perf_counter()
        ref = np.array(mi.render(scene, spp=ref_spp, seed=ref_key), np.float64)[..., :3]
        ref_seconds = time.perf_counter() - t0
        ref_label = (f"mitsuba render at {ref_spp} spp ({REFERENCE_SPP_FACTOR}x the largest spp, "
                     f"seed {ref_key})")

    acc = np.zeros((h, w, 3))
    total_s = 0.0
    points = []
    stopped = False
    for i, (p, n) in enumerate(zip(pts, incs, strict=True)):
        (img,), (dt,) = render_mitsuba(scene, [n], seed0=key * 1000 + i)
        acc += img * n
        total_s += dt
        pt = {"spp": p, "seconds": total_s, "samples_per_second": w * h * p / total_s,
              **point_metrics(acc / p, ref)}
        pt["relmse_spp"] = pt["relmse"] * p
        points.append(pt)
        if progress:
            progress(pt)
        if time_budget is not None and total_s > time_budget and p != pts[-1]:
            stopped = True
            break
    # First-call cost: what the warm-up took beyond the measured time of the same increments.
    first_call = sum(warm_secs[: len(points)]) - total_s
    fit = fit_slope([q["spp"] for q in points], [q["relmse"] for q in points])
    return {
        "scene": str(scene_path),
        "reference": ref_label,
        "device": f"cpu ({os.cpu_count()} cores)" if not variant.startswith("cuda") else "cuda",
        "compile_seconds": max(0.0, first_call),
        "slope": None if math.isnan(fit.slope) else fit.slope,
        "slope_flagged": fit.flagged,
        "slope_threshold": fit.threshold,
        "points": points,
        "renderer": f"mitsuba {mi.__version__} ({variant})",
        "width": w,
        "height": h,
        "key": key,
        "seed": key,  # the former name of "key"
        "depth": desc.camera.depth,
        "warmup_seconds": warm_total,
        "load_seconds": load_s,
        "reference_key": ref_key,
        "reference_seed": ref_key,  # the former name of "reference_key"
        "reference_spp": ref_spp,
        "reference_seconds": ref_seconds,
        "notes": notes,
        "stopped_by_time_budget": stopped,
    }


def _resolution(text):
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", help="a jaxpt scene file")
    p.add_argument("--reference", help="reference image (.exr); box-downsampled when an integer multiple")
    p.add_argument("--spp", default="1,2,4,8,16,32,64", help="spp points (default 1,2,4,...,64)")
    p.add_argument("--key", "--seed", dest="key", type=int, default=0,
                   help="random seed, as jaxpt converge's --key (default 0; also written --seed)")
    p.add_argument("--resolution", type=_resolution, metavar="WxH")
    p.add_argument("--depth", type=int)
    p.add_argument("--time-budget", type=float, metavar="SECONDS")
    p.add_argument("--mi-variant", default="llvm_ad_rgb", help="Mitsuba variant (default llvm_ad_rgb)")
    p.add_argument("--threads", type=int, help="drjit worker threads (default: all cores)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--save-json", metavar="PATH", help="also write the JSON report to PATH")
    p.add_argument("--plot", metavar="OUT.png", help="log-log relMSE against seconds")
    p.add_argument("--overlay", action="append", default=[], metavar="REPORT.json",
                   help="jaxpt converge --json reports drawn in the same --plot (repeatable)")
    p.add_argument("--label", action="append", default=[], help="labels for the overlays, in order")
    p.add_argument("--dump-dict", action="store_true", help="print the translated scene dict and stop")
    args = p.parse_args(argv)
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        print("compare_mitsuba: Mitsuba 3 is not installed: pip install mitsuba", file=sys.stderr)
        return 1
    if args.dump_dict:
        desc = load_scene(args.scene)
        print(json.dumps(scene_dict(desc)[0], indent=1))
        return 0
    if args.plot:
        check_plot_available()
    pts = parse_spp_points(args.spp)

    def progress(pt):
        if not args.json:
            print(f"mitsuba: {pt['spp']} spp, {pt['seconds']:.2f} s, relMSE {pt['relmse']:.4g}",
                  file=sys.stderr)

    rep = mitsuba_convergence(args.scene, spp_points=pts, reference=args.reference, key=args.key,
                              resolution=args.resolution, depth=args.depth, variant=args.mi_variant,
                              time_budget=args.time_budget, threads=args.threads, progress=progress)
    if args.save_json:
        Path(args.save_json).write_text(json.dumps(rep, indent=2) + "\n")
    if args.plot:
        others = [json.loads(Path(f).read_text()) for f in args.overlay]
        labels = None
        if args.label or others:
            names = list(args.label) + [None] * len(others)
            labels = [rep["renderer"]] + [names[i] or f"{o.get('renderer', 'jaxpt')} nee "
                                          f"{'on' if o.get('nee', True) else 'off'} ({o.get('device')})"
                                          for i, o in enumerate(others)]
        rep["plot"] = str(plot_convergence([rep] + others, args.plot, labels=labels))
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(format_report(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
