"""Convergence measurements: error against samples per pixel and against render time.

``convergence(scene, spp_points=[1, 2, 4, ...])`` renders one progressive session and stops at
each spp point (the 64 spp image is the 32 spp one plus 32 more samples), times the passes after
compilation (compile time is reported on its own), and compares each image with a reference:

- ``relmse`` (mean of ``(img - ref)^2 / (ref^2 + 0.01)``), ``rmse``, ``delta_e`` (mean CIEDE2000),
  see :mod:`jaxpt.metrics`;
- ``relmse * spp``: flat for an unbiased estimator with independent samples (``rng="hash"``),
  whose variance falls as ``1/spp``; falling for the default stratified sampler (``"sobol"``),
  whose error falls faster;
- ``estimated_relmse``: the relMSE estimated from the session's own passes, with no reference
  (:class:`jaxpt.metrics.PassNoise`; None before 8 passes), beside the measured one, so that
  the estimate behind ``jaxpt render --target-relmse`` can be checked on any scene;
- the least-squares slope of ``log relMSE`` against ``log spp`` (:func:`fit_slope`): about -1 for
  an unbiased estimator; a slope flatter than ``-0.8`` is flagged: a bias (the error stops
  falling) or fireflies (rare huge samples that dominate the mean squared error).

The reference is an image file (``.exr``: linear) or, without one, a render of the same scene
with 16x the largest spp and another key (so that its noise is independent of the measured
images; it adds about ``1/16`` of the last point's relMSE to every point). A reference file whose
size is an integer multiple of the render's is box-downsampled: pixels are box-filtered (the
seed's pixel filter and Mitsuba's ``box``), so the mean of an ``f x f`` block of an image ``f``
times larger is exactly the reference of the pixel that covers the block.

Timing: passes hold ``spp_per_pass`` samples per pixel (default: enough to fill the device's path
pool); a pass is cut short where a spp point falls inside it, so every point is reached exactly.
Seconds are cumulative render seconds (each pass blocks until done); the error metrics, the
reference and the compilation are outside them.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from . import metrics, options

__all__ = [
    "DEFAULT_SPP_POINTS",
    "SLOPE_THRESHOLD",
    "REFERENCE_SPP_FACTOR",
    "SlopeFit",
    "box_downsample",
    "check_plot_available",
    "convergence",
    "devices_note",
    "fit_slope",
    "format_report",
    "load_reference",
    "parse_spp_points",
    "plot_convergence",
    "point_metrics",
    "reference_key",
    "reference_seed",
]

DEFAULT_SPP_POINTS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
SLOPE_THRESHOLD = -0.8
REFERENCE_SPP_FACTOR = 16


class SlopeFit(NamedTuple):
    """Least-squares fit ``log(error) = slope * log(spp) + intercept``.

    ``flagged`` is True when the slope is flatter (greater) than the threshold: bias or
    fireflies. With fewer than two usable points the slope is NaN and nothing is flagged."""

    slope: float
    intercept: float
    flagged: bool
    threshold: float
    n: int


def fit_slope(spps: Sequence[float], errors: Sequence[float], *, threshold: float = SLOPE_THRESHOLD
              ) -> SlopeFit:
    """Slope of ``log(errors)`` against ``log(spps)`` (least squares, natural logs).

    Points with a non-positive or non-finite error or spp are left out (a zero error has no
    logarithm). An unbiased Monte Carlo estimator gives a relMSE slope near -1."""
    s = np.asarray(spps, np.float64).ravel()
    e = np.asarray(errors, np.float64).ravel()
    if s.shape != e.shape:
        raise ValueError(f"spps and errors differ in length: {s.size} vs {e.size}")
    ok = np.isfinite(s) & np.isfinite(e) & (s > 0) & (e > 0)
    x, y = np.log(s[ok]), np.log(e[ok])
    n = int(x.size)
    if n < 2 or np.ptp(x) == 0:
        return SlopeFit(math.nan, math.nan, False, float(threshold), n)
    slope, intercept = np.polyfit(x, y, 1)
    return SlopeFit(float(slope), float(intercept), bool(slope > threshold), float(threshold), n)


def parse_spp_points(text: str) -> list[int]:
    """``"1,2,4,8"`` -> ``[1, 2, 4, 8]``: positive, strictly increasing integers."""
    try:
        pts = [int(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise ValueError(f"expected comma-separated integers such as 1,2,4,8, found {text!r}") from None
    if not pts:
        raise ValueError("expected at least one spp point")
    if pts[0] < 1 or any(b <= a for a, b in zip(pts, pts[1:], strict=False)):
        raise ValueError(f"spp points must be positive and strictly increasing, found {text!r}")
    return pts


def reference_key(key: int) -> int:
    """The key (an int seed) of the rendered reference: another stream than ``key``'s."""
    return (int(key) + 0x5EED) & 0xFFFFFFFF


reference_seed = reference_key  # the former name


def box_downsample(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Box-filter an (H, W, C) image down to (height, width); H and W must be integer multiples."""
    a = np.asarray(img, np.float64)
    h, w = a.shape[:2]
    if (h, w) == (height, width):
        return a
    if h % height or w % width:
        raise ValueError(f"the reference is {w}x{h}, which is not an integer multiple of the render's "
                         f"{width}x{height}")
    fy, fx = h // height, w // width
    return a.reshape(height, fy, width, fx, *a.shape[2:]).mean(axis=(1, 3))


def load_reference(path: str | os.PathLike, width: int, height: int) -> tuple[np.ndarray, str]:
    """Read a reference image and box-downsample it to (height, width); returns (image, note)."""
    from .io.image import read_image

    ref = read_image(path)
    h, w = ref.shape[:2]
    if (h, w) == (height, width):
        return ref.astype(np.float64), f"{path}"
    out = box_downsample(ref, height, width)
    return out, f"{path} ({w}x{h}, box-downsampled {w // width}x{h // height} to {width}x{height})"


def point_metrics(img: np.ndarray, ref: np.ndarray) -> dict:
    """The error metrics of one image against the reference."""
    return {
        "relmse": metrics.relmse(img, ref),
        "rmse": metrics.rmse(img, ref),
        "delta_e": metrics.mean_delta_e(img, ref),
    }


def first_below(points, reference, target, max_seconds) -> dict:
    """The first of ``points`` ((spp, seconds, image) in order) whose relMSE is at most
    ``target``, looking until ``max_seconds``: the time to an error (``jaxpt bench``)."""
    trace = []
    for spp, secs, img in points:
        e = metrics.relmse(img, reference)
        trace.append((spp, round(secs, 3), e))
        if e <= target:
            return {"target": target, "seconds": secs, "spp": spp, "relmse": e, "trace": trace[-5:]}
        if secs >= max_seconds:
            break
    return {"target": target, "seconds": None, "spp": spp, "relmse": e, "trace": trace[-5:],
            "note": f"not reached in {max_seconds} s"}


def desc_for(scene, resolution=None, depth=None):
    """(SceneDesc, name) of a scene file or description, with RES ``(w, h)`` and DEPTH
    replaced where given (validated)."""
    from .io.description import SceneDesc
    from .io.scene_file import load_scene

    if isinstance(scene, SceneDesc):
        desc, name = scene, scene.source or "<SceneDesc>"
    else:
        desc, name = load_scene(scene), str(scene)
    changes = {}
    if resolution is not None:
        changes["width"], changes["height"] = (int(resolution[0]), int(resolution[1]))
    if depth is not None:
        changes["depth"] = int(depth)
    return desc.with_camera(**changes), name


def convergence(scene, *, spp_points: Sequence[int] = DEFAULT_SPP_POINTS,
                reference: str | os.PathLike | np.ndarray | None = None, key: int = 0, nee: bool = True,
                depth: int | None = None, filter: options.Filter = "box", variant: options.Variant = "regen",
                resolution: tuple[int, int] | None = None, time_budget: float | None = None,
                spp_per_pass: int | None = None, pool_size: int | None = None, frame: int = 0,
                rng: options.Rng | None = None, reference_factor: int = REFERENCE_SPP_FACTOR,
                devices=None, progress: Callable[[dict], None] | None = None, seed: int | None = None
                ) -> dict:
    """Measure error against spp and render time; returns the JSON-shaped report.

    Args:
      scene: a scene file path or a :class:`SceneDesc`.
      spp_points: strictly increasing spp at which the image is measured.
      reference: an image file (box-downsampled when an integer multiple of the render's size),
        an (H, W, 3) array, or None: render one at ``reference_factor`` x the largest spp with
        :func:`reference_key` ``(key)``.
      key: the measured session's random seed (an int), as :class:`RenderSession`'s ``key=``;
        ``seed=`` is its deprecated former name.
      nee, depth, filter, variant, pool_size, spp_per_pass, rng: passed to :class:`RenderSession`
        (``rng`` None: its default sampler).
      resolution: (width, height) replacing the scene's RES.
      devices: as for :class:`RenderSession`: None (one device) or the devices each pass is
        split across (``"all"``, a count, a list); the rendered reference uses the same ones.
        Every point is still reached exactly: the passes left are planned anew at each point.
      time_budget: stop adding points once the cumulative render seconds exceed it (the point
        that crossed it is kept).
      progress: called with each point's dict as it is measured.

    Returns:
      ``{"scene", "reference", "device", "compile_seconds", "slope", "points": [{"spp",
      "seconds", "samples_per_second", "relmse", "rmse", "delta_e", "relmse_spp",
      "estimated_relmse"}, ...], ...}``
      plus ``width``, ``height``, ``key``, ``nee``, ``depth``, ``variant``, ``filter``,
      ``spp_per_pass``, ``slope_flagged``, ``slope_threshold``, ``reference_key``,
      ``reference_spp`` and ``reference_seconds`` (None for a file), ``stopped_by_time_budget``;
      ``seed`` and ``reference_seed`` repeat ``key`` and ``reference_key`` (their former names).
    """
    from .build import build_scene
    from .integrator.passes import device_kind
    from .render import NOISE_MIN_PASSES, RenderSession

    if seed is not None:
        key = options.renamed({"seed": seed}, ("seed",), "convergence")["key"]
    options.check("filter", filter)
    options.check("variant", variant)
    if rng is not None:
        options.check("rng", rng)
    pts = [int(p) for p in spp_points]
    if not pts or pts[0] < 1 or any(b <= a for a, b in zip(pts, pts[1:], strict=False)):
        raise ValueError(f"spp points must be positive and strictly increasing, found {pts}")
    desc, scene_name = desc_for(scene, resolution, depth)
    built = build_scene(desc, frame=frame)
    width, height = desc.camera.width, desc.camera.height
    session_kw = dict(depth=desc.camera.depth, filter=filter, nee=nee, variant=variant, pool_size=pool_size,
                      devices=devices)
    if rng is not None:
        session_kw["rng"] = rng

    ref_key = ref_spp = ref_seconds = None
    if isinstance(reference, np.ndarray):
        ref, ref_label = box_downsample(reference, height, width), "<array>"
    elif reference is not None:
        ref, ref_label = load_reference(reference, width, height)

    session = RenderSession(built, spp=pts[-1], key=key, spp_per_pass=spp_per_pass, **session_kw)
    compile_s = session.compile()

    if reference is None:
        ref_spp = int(reference_factor) * pts[-1]
        ref_key = reference_key(key)
        # The same pass size as the measured session: one compiled program serves both.
        rs = RenderSession(built, spp=ref_spp, key=ref_key, spp_per_pass=session.cfg.spp_per_pass,
                           **session_kw)
        for _ in rs.passes():
            pass
        ref = rs.image().astype(np.float64)
        ref_seconds = rs.render_seconds
        ref_label = (f"jaxpt render at {ref_spp} spp ({reference_factor}x the largest spp, "
                     f"key {ref_key}, nee {'on' if nee else 'off'})")
    if ref.shape != (height, width, 3):
        raise ValueError(f"the reference has shape {ref.shape}, expected {(height, width, 3)}")

    pixels = width * height
    points = []
    stopped = False
    noise = metrics.PassNoise(min_passes=NOISE_MIN_PASSES)  # from the passes, outside the seconds
    for p in pts:
        session.spp = p  # passes end exactly at this point (the last one may be cut short)
        while not session.done:
            session.step()
            noise.add_running_sum(session.device_sum(), session.spp_done)  # kept on the device
        img = session.image()
        secs = session.render_seconds
        pt = {"spp": p, "seconds": secs,
              "samples_per_second": pixels * p / secs if secs > 0 else None,
              **point_metrics(img, ref)}
        pt["relmse_spp"] = pt["relmse"] * p
        pt["estimated_relmse"] = noise.relmse()
        points.append(pt)
        if progress is not None:
            progress(pt)
        if time_budget is not None and secs > time_budget and p != pts[-1]:
            stopped = True
            break

    fit = fit_slope([q["spp"] for q in points], [q["relmse"] for q in points])
    return {
        "scene": scene_name,
        "reference": ref_label,
        "device": device_kind(),
        "devices": session.n_devices,
        "compile_seconds": compile_s,
        "slope": None if math.isnan(fit.slope) else fit.slope,
        "slope_flagged": fit.flagged,
        "slope_threshold": fit.threshold,
        "points": points,
        "renderer": "jaxpt",
        "width": width,
        "height": height,
        "key": int(key),
        "seed": int(key),  # the former name of "key"
        "nee": bool(nee),
        "depth": desc.camera.depth,
        "variant": variant,
        "rng": session.cfg.rng,
        "filter": filter,
        "spp_per_pass": session.cfg.spp_per_pass,
        "pool_size": session.cfg.pool_size,
        "reference_key": ref_key,
        "reference_seed": ref_key,  # the former name of "reference_key"
        "reference_spp": ref_spp,
        "reference_seconds": ref_seconds,
        "nonfinite_samples": session.nonfinite_samples,
        "stopped_by_time_budget": stopped,
    }


# ---------------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------------

TABLE_HEADER = ("spp", "seconds", "samples/s", "relMSE", "RMSE", "mean dE2000", "relMSE*spp", "est. relMSE")


def _fmt(v, spec):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def format_table(points: Sequence[dict]) -> str:
    """The points as an aligned text table (one header line, one line per point)."""
    rows = [TABLE_HEADER]
    for p in points:
        rows.append((str(p["spp"]), _fmt(p["seconds"], ".3f"), _fmt(p["samples_per_second"], ".3e"),
                     _fmt(p["relmse"], ".4g"), _fmt(p["rmse"], ".4g"), _fmt(p["delta_e"], ".3f"),
                     _fmt(p.get("relmse_spp", p["relmse"] * p["spp"]), ".4g"),
                     _fmt(p.get("estimated_relmse"), ".4g")))
    widths = [max(len(r[i]) for r in rows) for i in range(len(TABLE_HEADER))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows)


def slope_line(report: dict) -> str:
    s = report.get("slope")
    if s is None:
        return "slope of log relMSE against log spp: - (needs two points or more)"
    thr = report.get("slope_threshold", SLOPE_THRESHOLD)
    verdict = (f"FLAGGED: flatter than {thr:g}: bias or fireflies" if report.get("slope_flagged")
               else f"ok (unbiased: about -1, steeper with a stratified sampler; flagged when flatter "
                    f"than {thr:g})")
    return f"slope of log relMSE against log spp: {s:.3f}  {verdict}"


def devices_note(report: dict) -> str:
    n = report.get("devices") or 1
    return f" x {n} devices" if n > 1 else ""


def format_report(report: dict) -> str:
    """The human-readable report: what was measured, the table, the slope line."""
    head = [f"scene: {report['scene']} ({report.get('width')}x{report.get('height')})",
            f"reference: {report['reference']}",
            f"device: {report['device']}{devices_note(report)}; renderer: {report.get('renderer', 'jaxpt')}"]
    if report.get("renderer", "jaxpt") == "jaxpt":
        head.append(f"nee {'on' if report.get('nee', True) else 'off'}, depth {report.get('depth')}, "
                    f"variant {report.get('variant')}, filter {report.get('filter')}, "
                    f"key {report.get('key', report.get('seed'))}, {report.get('spp_per_pass')} spp per pass")
    for note in report.get("notes", ()):
        head.append(note)
    head.append(f"compile: {report['compile_seconds']:.2f} s (not included in seconds)")
    tail = [slope_line(report)]
    if report.get("stopped_by_time_budget"):
        tail.append("stopped early: the time budget was spent")
    return "\n".join(head + ["", format_table(report["points"]), ""] + tail)


class PlotUnavailable(RuntimeError):
    """matplotlib (the ``plot`` extra) is not installed."""


def check_plot_available() -> None:
    """Raise :class:`PlotUnavailable` with an install hint when matplotlib is missing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise PlotUnavailable("--plot needs matplotlib, which is not installed: "
                              "pip install 'jaxpt[plot]' (or pip install matplotlib)") from None


def plot_convergence(reports: Sequence[dict], path: str | os.PathLike, *, labels: Sequence[str] | None = None,
                     metric: str = "relmse", title: str | None = None) -> Path:
    """A log-log figure of ``metric`` against cumulative render seconds, one line per report."""
    check_plot_available()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=110)
    for i, r in enumerate(reports):
        pts = [p for p in r["points"] if p["seconds"] and p["seconds"] > 0 and p[metric] and p[metric] > 0]
        if not pts:
            continue
        label = labels[i] if labels else f"{r.get('renderer', 'jaxpt')} ({r.get('device')})"
        xs, ys = [p["seconds"] for p in pts], [p[metric] for p in pts]
        ax.loglog(xs, ys, "o-", label=label)
        for p in pts[:: max(1, len(pts) // 4)]:
            ax.annotate(f"{p['spp']}", (p["seconds"], p[metric]), textcoords="offset points",
                        xytext=(3, 3), fontsize=7)
    ax.set_xlabel("render seconds (cumulative, compilation excluded)")
    ax.set_ylabel({"relmse": "relMSE", "rmse": "RMSE", "delta_e": "mean dE2000"}.get(metric, metric))
    ax.grid(True, which="both", alpha=0.3)
    if title is None and reports:
        r0 = reports[0]
        title = f"{Path(str(r0['scene'])).name} {r0.get('width')}x{r0.get('height')}: error vs time"
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
