"""The ``jaxpt`` command line: a thin shell over the public API.

    jaxpt render [SCENE] [--spp N] [--depth D] [--resolution WxH] [--frame K | --all-frames]
                 [--output PATH] [--key K] [--filter box|tent|gaussian] [--no-nee]
                 [--pool-size N] [--variant regen|mask|compact|sort] [--rng sobol|hash|threefry]
                 [--light-sampling area|solid_angle] [--json] [--quiet]
                 [--devices N|all | --workers N] [--reduction psum|ordered] [--spp-per-pass K]
                 [--coordinator HOST:PORT --num-processes N --process-id I]
    jaxpt info [SCENE] [--json]
    jaxpt converge [SCENE] [--reference REF.exr] [--spp 1,2,4,...,1024] [--time-budget SECONDS]
                   [--key K] [--plot OUT.png] [--json] [--no-nee] [--resolution WxH]
                   [--variant regen|mask|compact|sort] [--rng sobol|hash|threefry] [--depth D]
                   [--filter box|tent|gaussian] [--devices N|all]
    jaxpt grad [SCENE] --wrt focus_distance|fovy [--spp N] [--key K] [--gradient exact|naive]
               [--filter tent|gaussian|box] [--resolution WxH] [--depth D] [--output D.exr] [--json]
    jaxpt bench ...     (delegates to jaxpt.tools.bench; see ``jaxpt bench --help``)
    jaxpt check ...     (delegates to jaxpt.tools.check; see ``jaxpt check --help``)

SCENE may be written ``scene=FILE`` (the seed program's form) and defaults to the bundled
``cornell.txt``. The flags use the library's names (``--key`` is ``key=``, ``--gradient``
``gradient=``, ``--output`` the camera's ``output``); the former spellings ``--seed``,
``--out``, ``--method`` and ``--wrt focal`` still work, and the JSON reports keep their former
keys (``"seed"``, ``"method"``) beside the current ones. Without a command, ``render`` is
meant (``jaxpt scene=FILE`` works as the seed's program did); a bare ``jaxpt`` prints the
usage and exits 2 without rendering.

``--help`` and argument errors import no JAX (the library is imported by the commands that
need it). ``render``, ``converge`` and ``grad`` keep JAX's persistent compilation cache in
``$JAXPT_CACHE_DIR`` (default ``$XDG_CACHE_HOME/jaxpt/xla``, else ``~/.cache/jaxpt/xla``;
empty, ``0`` or ``off``: none; ``--no-cache``: not this run), and beside it, in ``programs/``,
the compiled pass program that ``render`` and ``converge`` load on a hit without tracing it
(``jaxpt.integrator.program_cache``); ``render --json`` reports ``compile_cached`` and
``compile_from``. The library API never turns the cache on.

Exit status:
  0    done; the image(s) are written (``grad``: the derivative and the primal, both .exr).
  1    an unexpected failure (a message on stderr; ``JAXPT_TRACEBACK=1`` shows the traceback).
  2    a rejected scene (the :class:`SceneError` text, ``FILE:LINE: ...``) or bad arguments;
       nothing is rendered or written. ``converge --plot`` without matplotlib installed is
       reported here too, before anything is rendered, and so are ``grad --filter box`` with
       ``--gradient exact`` (the exact derivative needs a smooth filter) and a ``grad --output``
       that is not .exr (the derivative is signed).
  3    an environment error: the output cannot be written (found before rendering where it
       can be), the disk is full, the memory is too small (an upfront estimate refuses a
       resolution too large for the film); one line on stderr. If the final write fails,
       the image is written to the system's temporary directory and the message says where.
  130  interrupted (Ctrl-C): the passes done so far are written as the image, and stderr says
       so; the status still tells scripts that the image has fewer samples than asked for.
       A Ctrl-C while compiling stops once the compilation ends, writing nothing. A second
       Ctrl-C stops at once without writing.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import re
import signal
import sys
import tempfile
import threading
import time
import warnings
import traceback
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported on first use (``_api``): ``--help`` and bad arguments never start JAX
    from ..build import build_scene
    from ..bundled import bundled_scene
    from ..io.description import SceneDesc
    from ..io.image import output_path, unwritable_reason, write_image
    from ..integrator.passes import device_kind
    from ..render import RenderSession
    from ..io.scene_file import load_scene

from .. import options
from ..errors import SceneError

__all__ = ["main"]

PROG = "jaxpt"
EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_ENVIRONMENT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
_COMMANDS = ("render", "info", "converge", "grad", "bench", "check")
_DELEGATED = {"bench": "jaxpt.tools.bench", "check": "jaxpt.tools.check"}
EPILOG = ("Exit status: 0 done, 1 unexpected failure, 2 rejected scene or bad arguments, "
          "3 environment error (output not writable, disk full, out of memory), "
          "130 interrupted (the image so far is written). "
          "The compiled render program is cached in $JAXPT_CACHE_DIR (default "
          "$XDG_CACHE_HOME/jaxpt/xla or ~/.cache/jaxpt/xla; empty, 0 or off: no cache; "
          "--no-cache: not this run).")

# The library, imported on first use by the commands that need it (``_api``). A test may
# replace one of these names on the module (``monkeypatch.setattr(cli, "RenderSession", ...)``).
_LAZY = {"build_scene": "build", "bundled_scene": "bundled", "SceneDesc": "io.description",
         "output_path": "io.image", "write_image": "io.image", "unwritable_reason": "io.image",
         "RenderSession": "render", "device_kind": "integrator.passes", "load_scene": "io.scene_file"}


def _api() -> None:
    """Import the library's names that the commands use (JAX among them), once."""
    import importlib

    g = globals()
    for name, module in _LAZY.items():
        if name not in g:
            g[name] = getattr(importlib.import_module(f"..{module}", __package__), name)


def __getattr__(name: str):  # ``cli.RenderSession`` and friends, imported when first asked for
    if name in _LAZY:
        _api()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("jaxpt")
    except metadata.PackageNotFoundError:  # a source tree that is not installed
        return "0.0.0+unknown"


class _VersionAction(argparse.Action):
    """``--version``, looked up only when asked for."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{PROG} {_version()}")
        parser.exit()


class UsageError(Exception):
    """Bad arguments found after argparse (exit status 2)."""


class EnvironmentProblem(Exception):
    """The machine, not the scene or the arguments: an output that cannot be written, a full
    disk, not enough memory (exit status 3)."""


# ---------------------------------------------------------------------------------------------
# Arguments
# ---------------------------------------------------------------------------------------------


def _resolution(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT with positive integers (e.g. 400x300), "
                                         f"found {text!r}")
    return int(m.group(1)), int(m.group(2))


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, found {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, found {v}")
        return v

    parse.__name__ = f"integer >= {lo}"
    return parse


def _option(name: str, choices: tuple[str, ...] | None = None) -> dict:
    """``add_argument`` keywords of a string option of the renderer (:mod:`jaxpt.options`): its
    allowed values (``choices``: a subset) and a type whose error is the library's message."""
    allowed = options.CHOICES[name] if choices is None else choices

    def parse(text: str) -> str:
        try:
            return options.check(name, text, allowed)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    parse.__name__ = name
    return {"type": parse, "choices": allowed}


def _spp_count(text: str) -> int:
    """An argparse type: samples per pixel, 1 to ``options.MAX_SPP`` (the library's check)."""
    v = _int_at_least(-(2**63))(text)
    try:
        return options.check_spp(v)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


# ``--key`` (the library's ``key=``), also written ``--seed``: the random seed of render,
# converge and grad.
_KEY_FLAGS = ("--key", "--seed")
_KEY_ARGS = dict(dest="key", type=int, default=0, metavar="K",
                 help="random seed, the library's key= (default 0; also written --seed)")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="A physically based wavefront path tracer in JAX.",
        epilog=EPILOG)
    p.add_argument("--version", action=_VersionAction, help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    scene_help = "scene file, also written scene=FILE (default: the bundled cornell.txt)"

    r = sub.add_parser("render", help="render a scene to an image file", epilog=EPILOG,
                       description="Render a scene progressively and write the image (.exr linear, "
                                   ".png sRGB; other extensions are written as .png beside them).")
    r.add_argument("scene", nargs="?", metavar="SCENE", help=scene_help)
    r.add_argument("--spp", type=_spp_count, metavar="N",
                   help="samples per pixel (replaces ITERATIONS)")
    r.add_argument("--depth", type=_int_at_least(0), metavar="D", help="longest path in segments "
                   "(replaces DEPTH)")
    r.add_argument("--resolution", type=_resolution, metavar="WxH", help="image size (replaces RES)")
    frames = r.add_mutually_exclusive_group()
    frames.add_argument("--frame", type=_int_at_least(0), default=0, metavar="K",
                        help="render frame K (default 0), written to the output name")
    frames.add_argument("--all-frames", action="store_true",
                        help="render every frame, frame N written as name.N.ext")
    r.add_argument("--output", "--out", dest="output", metavar="PATH",
                   help="output image, relative to the current directory (replaces FILE; also "
                        "written --out)")
    r.add_argument("--write-every", type=_positive_float, metavar="SECONDS",
                   help="also write the image so far after the first pass to end SECONDS or more after "
                        "the last write (each write replaces the whole file at once)")
    r.add_argument(*_KEY_FLAGS, **_KEY_ARGS)
    r.add_argument("--filter", **_option("filter"), default=options.DEFAULT_FILTER,
                   help="pixel reconstruction filter (default box)")
    r.add_argument("--no-nee", dest="nee", action="store_false",
                   help="no next-event estimation (plain path tracing)")
    r.add_argument("--pool-size", type=_int_at_least(1), metavar="N", help="lanes in the path pool "
                   "(default per device; rounded up to a multiple of 32)")
    r.add_argument("--variant", **_option("variant"), default=options.DEFAULT_VARIANT,
                   help="path pool strategy (default regen)")
    r.add_argument("--rng", **_option("rng"), default=options.DEFAULT_RNG,
                   help="sampler: sobol (default; Owen-scrambled Sobol, stratified per pixel), hash "
                        "(independent uniforms), threefry (JAX's generator)")
    r.add_argument("--light-sampling", **_option("light_sampling"), default=options.DEFAULT_LIGHT_SAMPLING,
                   help="cube lights: area (default; the faces the point sees, by area) or solid_angle "
                        "(near faces uniformly in solid angle: fewer samples, dearer ones on a CPU)")
    r.add_argument("--target-relmse", type=_positive_relmse, metavar="X",
                   help="stop once the relMSE estimated from the passes (no reference: "
                        "jaxpt.metrics.PassNoise) is at most X, the spp being the most; the estimate "
                        "errs high, so the render stops late rather than early")
    r.add_argument("--json", action="store_true", help="print one JSON object with the run's figures")
    r.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (see JAXPT_CACHE_DIR below)")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar and no summary line")
    r.add_argument("--spp-per-pass", type=_int_at_least(1), metavar="K",
                   help="samples per pixel per pass, per device (default from the image size, device "
                        "and device count)")
    dist = r.add_argument_group("several devices and hosts (docs/DISTRIBUTED.md)")
    dist.add_argument("--devices", type=_devices, metavar="N|all",
                      help="split the samples across N devices (or all), one image reduction per pass; "
                           "default: all devices when several processes run; on a CPU, one device per core "
                           "(JAXPT_CPU_DEVICES=1: one device); else one device")
    dist.add_argument("--workers", type=_int_at_least(1), metavar="N",
                      help="on a CPU: N worker processes, each pinned to its own cores with one device, "
                           "their images summed once at the end (1.2x the samples/s of one process's "
                           "devices at 800x800 on a 2-core CPU; each worker compiles the pass program "
                           "itself, once for all frames of --all-frames; docs/DISTRIBUTED.md)")
    dist.add_argument("--reduction", **_option("reduction"), default=options.DEFAULT_REDUCTION,
                      help="how the devices' images are summed each pass: psum (all-reduce, default) "
                           "or ordered (gathered and added in device order: bit-identical to one "
                           "device with the same --spp-per-pass)")
    dist.add_argument("--coordinator", metavar="HOST:PORT",
                      help="multi-host: address of process 0's coordinator (initialises "
                           "jax.distributed; else JAX_COORDINATOR_ADDRESS)")
    dist.add_argument("--num-processes", type=_int_at_least(1), metavar="N",
                      help="multi-host: number of processes (else JAX_NUM_PROCESSES or cluster "
                           "auto-detection)")
    dist.add_argument("--process-id", type=_int_at_least(0), metavar="I",
                      help="multi-host: this process's index, 0..N-1 (else JAX_PROCESS_ID or cluster "
                           "auto-detection); process 0 writes the image and prints")

    i = sub.add_parser("info", help="describe a scene: objects, materials, lights, frames, features")
    i.add_argument("scene", nargs="?", metavar="SCENE", help=scene_help)
    i.add_argument("--json", action="store_true", help="print one JSON object")

    c = sub.add_parser(
        "converge", epilog=EPILOG, help="measure error against spp and render time (convergence table)",
        description="Render progressively, stop at each spp point, and compare with a reference: "
                    "relMSE, RMSE, mean CIEDE2000 and relMSE*spp (flat for an unbiased estimator with "
                    "independent samples, --rng hash; falling with the default sobol sampler), "
                    "with the slope of log relMSE against log spp (about -1 when unbiased; flatter "
                    "than -0.8 is flagged as bias or fireflies). Seconds are cumulative render "
                    "seconds after compilation; compile time is reported separately.")
    c.add_argument("scene", nargs="?", metavar="SCENE", help=scene_help)
    c.add_argument("--reference", metavar="REF", help="reference image (.exr linear); one whose size is "
                   "an integer multiple of the render's is box-downsampled. Default: a render with "
                   "16x the largest spp and another key")
    c.add_argument("--spp", type=_spp_points, default=None, metavar="1,2,4,...",
                   help="spp points, strictly increasing (default 1,2,4,...,1024)")
    c.add_argument("--time-budget", type=_positive_float, metavar="SECONDS",
                   help="stop adding points once the cumulative render time exceeds this")
    c.add_argument(*_KEY_FLAGS, **_KEY_ARGS)
    c.add_argument("--plot", metavar="OUT.png", help="write a log-log figure of relMSE against seconds "
                   "(needs matplotlib: the 'plot' extra)")
    c.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    c.add_argument("--no-nee", dest="nee", action="store_false",
                   help="no next-event estimation (plain path tracing)")
    c.add_argument("--resolution", type=_resolution, metavar="WxH", help="image size (replaces RES)")
    c.add_argument("--depth", type=_int_at_least(0), metavar="D", help="longest path in segments "
                   "(replaces DEPTH)")
    c.add_argument("--filter", **_option("filter"), default=options.DEFAULT_FILTER,
                   help="pixel reconstruction filter (default box)")
    c.add_argument("--variant", **_option("variant"), default=options.DEFAULT_VARIANT,
                   help="path pool strategy (default regen)")
    c.add_argument("--rng", **_option("rng"), default=options.DEFAULT_RNG,
                   help="sampler: sobol (default; Owen-scrambled Sobol, stratified per pixel), hash "
                        "(independent uniforms), threefry (JAX's generator)")
    c.add_argument("--spp-per-pass", type=_int_at_least(1), metavar="K",
                   help="samples per pixel per pass (default from the image size and device)")
    c.add_argument("--devices", type=_devices, metavar="N|all",
                   help="split each pass across N devices (or all); default as for render: on a CPU, "
                        "one device per core")
    c.add_argument("--pool-size", type=_int_at_least(1), metavar="N", help="lanes in the path pool "
                   "(default per device; rounded up to a multiple of 32)")
    c.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (see JAXPT_CACHE_DIR below)")
    c.add_argument("--quiet", "-q", action="store_true", help="no per-point progress on stderr")

    g = sub.add_parser(
        "grad", epilog=EPILOG, help="render the derivative of the image with respect to a camera parameter",
        description="Render d image / d parameter (focus distance FOCAL, or FOVY in degrees) by "
                    "forward-mode AD through the renderer and write it as a linear float .exr "
                    "(signed), with the primal image beside it as NAME.primal.exr. The exact method "
                    "moves film positions instead of rays, so the derivative includes visibility "
                    "changes at silhouettes; it needs a smooth filter (tent or gaussian). The naive "
                    "method differentiates each ray and misses them. See docs/GRADIENTS.md.")
    g.add_argument("scene", nargs="?", metavar="SCENE", help=scene_help)
    g.add_argument("--wrt", **_option("wrt", ("focus_distance", "fovy", "focal")), required=True,
                   help="the camera parameter: focus_distance (the file's FOCAL; also written "
                        "focal) or fovy (degrees)")
    g.add_argument("--spp", type=_spp_count, metavar="N",
                   help="samples per pixel (replaces ITERATIONS)")
    g.add_argument(*_KEY_FLAGS, **_KEY_ARGS)
    g.add_argument("--gradient", "--method", dest="gradient", **_option("gradient"),
                   default=options.DEFAULT_GRADIENT,
                   help="exact (film reparametrisation, default) or naive (per-ray); also written "
                        "--method")
    g.add_argument("--filter", **_option("filter", ("tent", "gaussian", "box")), default="tent",
                   help="pixel reconstruction filter (default tent; box has no exact derivative)")
    g.add_argument("--resolution", type=_resolution, metavar="WxH", help="image size (replaces RES)")
    g.add_argument("--depth", type=_int_at_least(0), metavar="D", help="longest path in segments "
                   "(replaces DEPTH)")
    g.add_argument("--output", "--out", dest="output", metavar="D.exr",
                   help="derivative image (.exr), relative to the current directory; the primal goes "
                        "to D.primal.exr (default: STEM.d_WRT.exr from the scene's FILE; also written "
                        "--out)")
    g.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (see JAXPT_CACHE_DIR below)")
    g.add_argument("--json", action="store_true", help="print one JSON object with the run's figures")

    for name, what in (("bench", "throughput and compile-time benchmarks (jaxpt.tools.bench)"),
                       ("check", "correctness checks (jaxpt.tools.check)")):
        d = sub.add_parser(name, help=what, add_help=False)
        d.add_argument("rest", nargs=argparse.REMAINDER)
    return p


def _devices(text: str):
    if text.strip().lower() == "all":
        return "all"
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a device count or 'all', found {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a device count >= 1 or 'all', found {v}")
    return v


def _spp_points(text: str) -> list[int]:
    from ..converge import parse_spp_points

    try:
        return parse_spp_points(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive(what: str):
    """An argparse type: a finite positive float, errors saying it is ``what``."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = None
        if v is None or not v > 0 or v == float("inf"):
            raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}")
        return v
    return parse


_positive_float = _positive("a positive number of seconds")
_positive_relmse = _positive("a positive relMSE (e.g. 0.01)")


def _scene_path(arg: str | None) -> Path:
    if arg is None:
        return bundled_scene()
    if arg.startswith("scene=") and not Path(arg).exists():
        arg = arg[len("scene="):]
        if not arg:
            raise UsageError("scene=: expected a scene file name after 'scene='")
    return Path(arg)


def _load(arg: str | None) -> tuple[Path, SceneDesc]:
    path = _scene_path(arg)
    return path, load_scene(path)


def _with_overrides(desc: SceneDesc, args) -> SceneDesc:
    changes = {}
    if args.resolution is not None:
        changes["width"], changes["height"] = args.resolution
    if args.spp is not None:
        changes["spp"] = args.spp
    if args.depth is not None:
        changes["depth"] = args.depth
    if args.output is not None:
        changes["output"] = args.output
    return desc.with_camera(**changes)


# ---------------------------------------------------------------------------------------------
# Ctrl-C between passes
# ---------------------------------------------------------------------------------------------


class _StopAfterPass:
    """While active, the first Ctrl-C only sets ``requested``; the second raises at once."""

    def __init__(self):
        self.requested = False
        self._old = None

    def _handler(self, signum, frame):
        self.requested = True
        signal.signal(signal.SIGINT, self._old)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="sample", unit_scale=True, file=sys.stderr,
                dynamic_ncols=True, leave=True)


def _note(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------


def _init_devices(args):
    """Start jax.distributed when asked to (flags or environment), then pick the devices:
    ``None`` for the plain single-device path."""
    from ..parallel import distributed

    if args.process_id is not None and args.num_processes is not None and \
            args.process_id >= args.num_processes:
        raise UsageError(f"--process-id {args.process_id}: expected 0..{args.num_processes - 1} "
                         f"for --num-processes {args.num_processes}")
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except ValueError as e:
        raise UsageError(f"jax.distributed: {e}") from None
    return _pick_devices(args)


def _pick_devices(args):
    """``--devices``, or without it what a command-line render uses (``default_devices``), as a
    device list (``None``: the plain single-device path); a bad value is a usage error."""
    from ..parallel import distributed

    devices = args.devices if args.devices is not None else distributed.default_devices()
    try:
        return distributed.resolve_devices(devices)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _render(args) -> int:
    if args.workers is not None and args.all_frames:  # one set of workers for every frame
        from ..parallel.workers import WorkerPool

        with WorkerPool(args.workers) as pool:
            return _render_frames(args, pool)
    return _render_frames(args, None)


def _render_frames(args, worker_pool) -> int:
    t_start = time.perf_counter()
    if args.workers is not None and (args.devices is not None or args.coordinator or args.num_processes
                                     or args.process_id is not None):
        raise UsageError("--workers runs its own processes: it does not combine with --devices or the "
                         "multi-host flags")
    if args.workers is not None and args.target_relmse is not None:
        raise UsageError("--target-relmse estimates the error from every pass's image, which the workers "
                         "keep until the end: use it without --workers")
    scene_path, desc = _load(args.scene)
    desc = _with_overrides(desc, args)
    cam = desc.camera
    if cam.depth == 0:
        _note("warning: --depth 0 (DEPTH 0) traces no path segment: the image is black")
    frames = list(range(desc.num_frames)) if args.all_frames else [args.frame]
    device_list = None if args.workers is not None else _init_devices(args)
    import jax

    if args.workers is not None and jax.default_backend() != "cpu":
        raise UsageError(f"--workers renders on CPU cores; JAX's default device here is "
                         f"{jax.default_backend()} (use --devices)")

    writer = jax.process_index() == 0  # multi-host: process 0 writes and prints
    if not writer:
        args.quiet, args.json = True, False

    # Build every frame and name every output before the first pass: a rejected scene or frame,
    # an output that cannot be written or an image too large for memory writes nothing.
    scenes = [build_scene(desc, frame=f) for f in frames]
    outputs = []
    for f in frames:
        out, warning = output_path(cam.output, frame=f if args.all_frames else None)
        if warning and not outputs:
            _note(f"warning: {warning}")
        if out.is_dir():
            raise UsageError(f"output {str(out)!r} is a directory")
        if writer:
            reason = unwritable_reason(out)
            if reason is not None:
                raise EnvironmentProblem(f"cannot write the output {str(out)!r}: {reason}")
        outputs.append(out)
    n_dev = args.workers or (1 if device_list is None else len(device_list))
    _check_memory(cam.width, cam.height, n_dev, noise=args.target_relmse is not None)

    show = not args.quiet and sys.stderr.isatty()
    status = not args.quiet
    pixels = cam.width * cam.height
    runs = []
    interrupted = False
    checkpoints = 0
    options = dict(key=args.key, depth=cam.depth, filter=args.filter, nee=args.nee,
                   pool_size=args.pool_size, variant=args.variant, spp_per_pass=args.spp_per_pass,
                   rng=args.rng, light_sampling=args.light_sampling)
    for f, scene, out in zip(frames, scenes, outputs, strict=True):
        t_frame = time.perf_counter()
        label = f"frame {f}" if args.all_frames else "render"
        if n_dev > 1:
            label += f" ({n_dev} {'workers' if args.workers else 'devices'})"
        if args.workers is not None:
            from ..parallel.workers import WorkerSession

            session = WorkerSession(scene, spp=cam.spp, workers=args.workers, pool=worker_pool,
                                    **options)
        else:
            session = RenderSession(scene, spp=cam.spp, devices=device_list, reduction=args.reduction,
                                    noise=args.target_relmse is not None, **options)
        estimate, reached, cached, compile_from = None, False, None, None
        with _StopAfterPass() as stop:
            try:
                if status:
                    _note(f"compiling the render program{f' for frame {f}' if args.all_frames else ''} "
                          f"({cam.width}x{cam.height}, depth {cam.depth}) ...")
                mark = args.cache.mark()
                session.compile()
                if args.workers is None:  # the workers compile in their own processes
                    loaded = getattr(session, "program_loaded", None)
                    cached = True if loaded else args.cache.cached_since(mark, session.compile_seconds)
                    compile_from = ("program cache" if loaded else "jax cache" if cached
                                    else "compiler")
                if status:
                    _note(f"compiled in {session.compile_seconds or 0.0:.2f} s"
                          + (" (cached)" if cached else ""))
                bar = _progress(pixels * session.spp, label, show)
                try:
                    done = 0
                    last_write = time.perf_counter()
                    for info in (() if stop.requested else session.passes()):  # Ctrl-C while compiling
                        if bar is not None:
                            bar.update(pixels * (info.spp_done - done))
                        done = info.spp_done
                        if stop.requested:
                            break
                        if args.target_relmse is not None:
                            estimate = session.noise.relmse()
                            if estimate is not None:
                                if bar is not None:
                                    bar.set_postfix_str(f"relMSE~{estimate:.2g}")
                                if estimate <= args.target_relmse:
                                    reached = True
                                    break
                        if (args.write_every is not None and not session.done
                                and time.perf_counter() - last_write >= args.write_every):
                            so_far = session.snapshot().image if args.workers is not None else session.image()
                            if writer:
                                _write(out, so_far)
                            checkpoints += 1
                            last_write = time.perf_counter()
                finally:
                    if bar is not None:
                        bar.close()
            except KeyboardInterrupt:  # a second Ctrl-C, or one during compilation
                stop.requested = True
        # A Ctrl-C after the last pass (or once the target was met) stops nothing.
        interrupted = stop.requested and session.spp_done < session.spp and not reached
        if interrupted and session.spp_done == 0:
            _note("interrupted before the first pass finished; nothing written")
            return EXIT_INTERRUPTED
        image = session.image()  # every process: its copy of the replicated image
        written = _write(out, image) if writer else out
        if interrupted:
            _note(f"interrupted: wrote {written} with {session.spp_done} of {session.spp} spp")
        runs.append(dict(frame=f, output=str(written), spp=session.spp_done,
                         compile_seconds=session.compile_seconds or 0.0,
                         render_seconds=session.render_seconds, nonfinite_samples=session.nonfinite_samples,
                         segments=session.segments, features=session.features,
                         pool_size=session.cfg.pool_size,
                         spp_per_pass=getattr(session.cfg, "spp_per_pass", None),
                         spp_per_device=list(getattr(session, "device_spp", [session.spp_done])),
                         estimated_relmse=estimate, reached_target=reached, compile_cached=cached,
                         compile_from=compile_from))
        if not args.quiet and not args.json:
            on = f", {n_dev} devices" if n_dev > 1 else ""
            est = "" if estimate is None else f", estimated relMSE {estimate:.3g}"
            dropped = (f"; {session.nonfinite_samples} non-finite samples dropped"
                       if session.nonfinite_samples else "")
            print(f"wrote {written} ({cam.width}x{cam.height}, {session.spp_done} spp{on}{est}; "
                  f"{time.perf_counter() - t_frame:.2f} s: compile {session.compile_seconds or 0.0:.2f} s"
                  f"{' (cached)' if cached else ''}, render {session.render_seconds:.2f} s{dropped})",
                  flush=True)
        if interrupted:
            break

    if args.json:
        render_s = sum(r["render_seconds"] for r in runs)
        samples = sum(pixels * r["spp"] for r in runs)
        segments = sum(r["segments"] for r in runs)
        one = not args.all_frames
        report = {
            "scene": str(scene_path),
            "output": runs[0]["output"] if one else [r["output"] for r in runs],
            "width": cam.width,
            "height": cam.height,
            "spp": runs[0]["spp"] if one else min(r["spp"] for r in runs),
            "spp_requested": cam.spp,
            "depth": cam.depth,
            "key": args.key,
            "seed": args.key,  # the former name of "key"
            "frame": runs[0]["frame"] if one else [r["frame"] for r in runs],
            "seconds": time.perf_counter() - t_start,
            "compile_seconds": sum(r["compile_seconds"] for r in runs),
            "render_seconds": render_s,
            "samples_per_second": samples / render_s if render_s > 0 else None,
            "segments_per_second": segments / render_s if render_s > 0 else None,
            "segments": segments,
            "device": device_kind(),
            "devices": n_dev,
            "processes": jax.process_count(),
            "workers": args.workers,
            "reduction": args.reduction if n_dev > 1 else None,
            "spp_per_pass": runs[0]["spp_per_pass"],
            "spp_per_device": runs[0]["spp_per_device"] if one else None,
            "features": sorted(set().union(*(r["features"] for r in runs))),
            "nonfinite_samples": sum(r["nonfinite_samples"] for r in runs),
            "variant": args.variant,
            "rng": args.rng,
            "light_sampling": args.light_sampling,
            "pool_size": runs[0]["pool_size"],
            "filter": args.filter,
            "nee": args.nee,
            "interrupted": interrupted,
            "checkpoints": checkpoints,
            "target_relmse": args.target_relmse,
            "estimated_relmse": runs[0]["estimated_relmse"] if one else [r["estimated_relmse"] for r in runs],
            "reached_target": runs[0]["reached_target"] if one else [r["reached_target"] for r in runs],
            "compile_cached": runs[0]["compile_cached"] if one else [r["compile_cached"] for r in runs],
            "compile_from": runs[0]["compile_from"] if one else [r["compile_from"] for r in runs],
            "compilation_cache": None if args.cache.dir is None else str(args.cache.dir),
            "version": _version(),
        }
        if not one:
            report["per_frame"] = [{k: v for k, v in r.items()
                                    if k not in ("features", "pool_size", "spp_per_pass")}
                                  for r in runs]
        print(json.dumps(report, indent=2), flush=True)
    return EXIT_INTERRUPTED if interrupted else EXIT_OK


def _write(out: Path, image) -> Path:
    """``write_image``; when that fails for the machine's reasons (disk full, a directory made
    read-only meanwhile), the image goes to the system's temporary directory instead, and the
    failure is an :class:`EnvironmentProblem` that says where it went."""
    try:
        return write_image(out, image)
    except OSError as e:
        reason = _environment_problem(e) or f"{type(e).__name__}: {e.strerror or e}"
        safe = Path(tempfile.gettempdir()) / f"jaxpt-{os.getpid()}-{Path(out).name}"
        try:
            saved = write_image(safe, image)
        except OSError:
            raise EnvironmentProblem(f"cannot write {str(out)!r} ({reason}), nor a copy in "
                                     f"{tempfile.gettempdir()!r}: the image is lost") from None
        raise EnvironmentProblem(f"cannot write {str(out)!r} ({reason}); the image was written to "
                                 f"{str(saved)!r} instead") from None


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (MemAvailable; else the physical memory)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


# Film-sized float32 RGB buffers a render holds at once, about: per device its running sum and
# the pass's new one; on the host the sum, the image and the file's encoding (PNG: float64).
_FILM_BUFFERS_PER_DEVICE, _FILM_BUFFERS_HOST, _NOISE_BUFFERS = 2, 6, 4


def film_bytes(width: int, height: int, devices: int = 1, noise: bool = False) -> int:
    """An estimate of the memory a ``width`` x ``height`` render needs for its images alone."""
    per_px = 12 * (_FILM_BUFFERS_PER_DEVICE * devices + _FILM_BUFFERS_HOST + (_NOISE_BUFFERS if noise else 0))
    return int(width) * int(height) * per_px


def _check_memory(width: int, height: int, devices: int, noise: bool) -> None:
    need, have = film_bytes(width, height, devices, noise), _available_memory()
    if have is not None and need > have:
        raise EnvironmentProblem(
            f"a {width}x{height} image needs about {need / 2**30:.1f} GiB of memory for its film and "
            f"buffers, and {have / 2**30:.1f} GiB is available: give a smaller --resolution")


def _info(args) -> int:
    scene_path, desc = _load(args.scene)
    features = build_scene(desc, frame=0).features.names()
    cam = desc.camera
    kinds: dict[str, int] = {}
    for o in desc.objects:
        kinds[o.kind] = kinds.get(o.kind, 0) + 1
    lights = sum(1 for o in desc.objects if desc.materials[o.material].is_emitter)
    out, warning = output_path(cam.output)
    report = {
        "scene": str(scene_path),
        "width": cam.width,
        "height": cam.height,
        "spp": cam.spp,
        "depth": cam.depth,
        "frames": desc.num_frames,
        "file": cam.output,  # FILE as written; "output": the path render writes
        "output": str(out),
        "materials": len(desc.materials),
        "objects": len(desc.objects),
        "objects_by_kind": dict(sorted(kinds.items())),
        "lights": lights,
        "thin_lens": cam.aperture > 0 and cam.focus_distance > 0,
        "features": list(features),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return EXIT_OK
    by_kind = ", ".join(f"{k} {n}" for k, n in report["objects_by_kind"].items()) or "none"
    rows = [
        ("scene", report["scene"]),
        ("resolution", f"{cam.width}x{cam.height}"),
        ("spp", cam.spp),
        ("depth", cam.depth),
        ("frames", desc.num_frames),
        ("output", cam.output if not warning else f"{cam.output} -> {out} (only .exr and .png are written)"),
        ("materials", len(desc.materials)),
        ("objects", f"{len(desc.objects)} ({by_kind})"),
        ("lights", lights),
        ("features", " ".join(features) or "none"),
    ]
    for k, v in rows:
        print(f"{k:<11}{v}")
    return EXIT_OK


def _converge(args) -> int:
    from .. import converge as cv

    scene_path = _scene_path(args.scene)
    if args.plot is not None:
        try:
            cv.check_plot_available()
        except cv.PlotUnavailable as e:
            raise UsageError(str(e)) from None
    if args.reference is not None and not Path(args.reference).is_file():
        raise UsageError(f"reference {args.reference!r}: no such file")
    desc = load_scene(scene_path)
    show = not args.quiet and not args.json

    def progress(pt):
        if show:
            _note(f"converge: {pt['spp']} spp, {pt['seconds']:.2f} s, relMSE {pt['relmse']:.4g}")

    try:
        report = cv.convergence(
            desc, spp_points=args.spp or list(cv.DEFAULT_SPP_POINTS), reference=args.reference,
            key=args.key, nee=args.nee, depth=args.depth, filter=args.filter, variant=args.variant,
            resolution=args.resolution, time_budget=args.time_budget, spp_per_pass=args.spp_per_pass,
            pool_size=args.pool_size, rng=args.rng, devices=_pick_devices(args), progress=progress)
    except ValueError as e:
        if isinstance(e, SceneError):
            raise
        raise UsageError(str(e)) from None
    report["scene"] = str(scene_path)
    if args.plot is not None:
        report["plot"] = str(cv.plot_convergence([report], args.plot))
    if args.json:
        print(json.dumps(report, indent=2), flush=True)
    else:
        print(cv.format_report(report), flush=True)
        if args.plot is not None:
            print(f"wrote {report['plot']}", flush=True)
    return EXIT_OK


_CACHE_OFF = ("", "0", "off", "no", "false", "none")
_CACHE_CONFIG = {"jax_compilation_cache_dir": None,  # set to the directory
                 "jax_persistent_cache_min_compile_time_secs": 0.0,  # the pass program, however quick
                 "jax_persistent_cache_min_entry_size_bytes": -1}  # and however small
# Compiled pass programs, loaded without tracing on a hit (jaxpt.integrator.program_cache),
# are kept in this subdirectory of the cache directory; JAX's own entries beside it.
PROGRAMS_SUBDIR = "programs"
_CACHE_EVENTS = {"/jax/compilation_cache/cache_hits": "hits",
                 "/jax/compilation_cache/cache_misses": "misses"}


def cache_dir() -> Path | None:
    """Where the command line keeps JAX's persistent compilation cache, or None for none:
    ``$JAXPT_CACHE_DIR`` (empty, ``0`` or ``off``: none), else ``$XDG_CACHE_HOME/jaxpt/xla``,
    else ``~/.cache/jaxpt/xla``. The library (``jaxpt.render``) never turns the cache on."""
    env = os.environ.get("JAXPT_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _CACHE_OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxpt" / "xla"


class _Cache:
    """The compilation cache of one command: its directory (None: off) and the cache hits and
    misses JAX reported while it was on."""

    def __init__(self, directory: Path | None):
        self.dir = directory
        self.hits = self.misses = 0
        self.observed = False  # JAX's monitoring events are being counted

    def _listener(self, event, *args, **kwargs):
        what = _CACHE_EVENTS.get(event)
        if what is not None:
            setattr(self, what, getattr(self, what) + 1)

    def mark(self) -> tuple[int, int]:
        return self.hits, self.misses

    def cached_since(self, mark: tuple[int, int], compile_seconds: float | None) -> bool | None:
        """Whether what compiled since ``mark`` came from the cache (None: the cache is off)."""
        if self.dir is None:
            return None
        if self.observed:
            return self.hits > mark[0] and self.misses == mark[1]
        # No monitoring events (another JAX): a compile from the cache takes well under a second.
        return compile_seconds is not None and compile_seconds < 0.5


class compilation_cache:
    """The command line's compilation cache as a context manager, for scripts that render as
    ``jaxpt render`` does (``benchmarks/bench_scenes.py``). While active, JAX's persistent
    compilation cache is on in ``cache_dir()`` (unless ``off``) for this process
    (``--workers`` processes compile for themselves); on exit the previous settings come back,
    so that ``cli.main`` called in a process leaves that process's JAX as it found it."""

    def __init__(self, off: bool):
        self.cache = _Cache(None if off else cache_dir())
        self._saved_config: dict = {}
        self._programs = None  # the executable cache's context (jaxpt.integrator.program_cache)

    def __enter__(self) -> _Cache:
        cache = self.cache
        if cache.dir is None:
            return cache
        try:
            cache.dir.mkdir(parents=True, exist_ok=True)
            if not os.access(cache.dir, os.W_OK | os.X_OK):
                raise PermissionError(errno.EACCES, "not writable", str(cache.dir))
        except OSError as e:
            _note(f"warning: compilation cache off: cannot use {str(cache.dir)!r} "
                  f"({e.strerror or e}); set JAXPT_CACHE_DIR to another directory, or to off")
            cache.dir = None
            return cache
        import jax

        values = {**_CACHE_CONFIG, "jax_compilation_cache_dir": str(cache.dir)}
        for name, value in values.items():
            try:
                self._saved_config[name] = getattr(jax.config, name)
                jax.config.update(name, value)
            except (AttributeError, KeyError, ValueError):  # a JAX without this option
                pass
        try:
            import jax.monitoring

            jax.monitoring.register_event_listener(cache._listener)
            cache.observed = True
        except (ImportError, AttributeError):
            pass
        from ..integrator import program_cache

        self._programs = program_cache.active(cache.dir / PROGRAMS_SUBDIR)
        self._programs.__enter__()
        return cache

    def __exit__(self, *exc):
        cache = self.cache
        if cache.dir is None:
            return False
        import jax

        if self._programs is not None:
            self._programs.__exit__(None, None, None)
            self._programs = None
        if cache.observed:
            try:
                jax.monitoring.unregister_event_listener(cache._listener)
            except (AttributeError, ValueError):
                pass
        for name, value in self._saved_config.items():
            jax.config.update(name, value)
        try:  # forget the cache JAX opened, so that later compiles in this process do not use it
            from jax._src import compilation_cache

            compilation_cache.reset_cache()
        except Exception:  # noqa: BLE001 -- private API; without it the settings are still restored
            pass
        return False


class _CompileClock:
    """Wall seconds JAX spends tracing, lowering and compiling while active: the union of the
    intervals its monitoring events report (nested traces overlap; a union counts them once)."""

    EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
              "/jax/core/compile/jaxpr_to_mlir_module_duration",
              "/jax/core/compile/backend_compile_duration")

    def __init__(self):
        self.spans: list[tuple[float, float]] = []

    def _listener(self, event, duration_secs, **kwargs):
        if event in self.EVENTS:
            end = time.perf_counter()
            self.spans.append((end - duration_secs, end))

    def __enter__(self):
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(self._listener)
        return self

    def __exit__(self, *exc):
        import jax.monitoring

        jax.monitoring.unregister_event_duration_listener(self._listener)
        return False

    @property
    def seconds(self) -> float:
        total, cur_start, cur_end = 0.0, None, None
        for a, b in sorted(self.spans):
            if cur_end is None or a > cur_end:
                if cur_end is not None:
                    total += cur_end - cur_start
                cur_start, cur_end = a, b
            else:
                cur_end = max(cur_end, b)
        if cur_end is not None:
            total += cur_end - cur_start
        return total


# The library's keyword arguments as the command line spells them, for its error messages.
_FLAG_OF = {"filter": "--filter", "gradient": "--gradient", "method": "--gradient", "spp": "--spp",
            "depth": "--depth", "wrt": "--wrt", "key": "--key", "spp_per_pass": "--spp-per-pass",
            "pool_size": "--pool-size", "variant": "--variant", "rng": "--rng"}


def _cli_spelling(message: str) -> str:
    """``use filter='tent'`` -> ``use --filter tent``: a message from the library, for the CLI."""
    def flag(m):
        name = m.group(1)
        return f"{_FLAG_OF[name]} {m.group(2)}" if name in _FLAG_OF else m.group(0)

    return re.sub(r"\b(\w+)=['\"]?([\w.+-]+)['\"]?", flag, message)


def _grad_outputs(args, cam) -> tuple[Path, Path]:
    if args.output is not None:
        out = Path(args.output)
    else:
        stem = Path(cam.output)
        out = stem.with_name(f"{stem.stem}.d_{args.wrt}.exr")
    if out.suffix.lower() != ".exr":
        raise UsageError(f"output {str(out)!r}: the derivative is signed and is written as linear "
                         "float .exr only; give --output NAME.exr")
    primal = out.with_name(f"{out.stem}.primal{out.suffix}")
    for p in (out, primal):
        if p.is_dir():
            raise UsageError(f"output {str(p)!r} is a directory")
    return out, primal


def _grad(args) -> int:
    import numpy as np

    from ..grad import camera_gradient

    t_start = time.perf_counter()
    scene_path, desc = _load(args.scene)
    # --output names the derivative, not FILE: the default name comes from FILE.
    desc = _with_overrides(desc, argparse.Namespace(**{**vars(args), "output": None}))
    cam = desc.camera
    out, primal_out = _grad_outputs(args, cam)
    scene = build_scene(desc, frame=0)
    wrt = "focus_distance" if args.wrt == "focal" else args.wrt  # the library's name
    if wrt == "focus_distance" and not scene.features.thin_lens:
        _note("warning: the camera has no thin lens (APERTURE or FOCAL is 0): the derivative "
              "with respect to the focus distance is zero")
    t_render = time.perf_counter()
    with _CompileClock() as clock:
        try:
            with warnings.catch_warnings():  # the CLI has said so in its own words above
                warnings.filterwarnings("ignore", message="the scene is a pinhole camera")
                img, d_img = camera_gradient(scene, wrt, spp=cam.spp, key=args.key,
                                             filter=args.filter, gradient=args.gradient, depth=cam.depth)
        except ValueError as e:
            if isinstance(e, SceneError):
                raise
            raise UsageError(_cli_spelling(str(e))) from None
    total_render = time.perf_counter() - t_render
    compile_s = min(clock.seconds, total_render)
    written = write_image(out, d_img)
    written_primal = write_image(primal_out, img)
    nonfinite = int(np.count_nonzero(~np.isfinite(d_img)))
    if args.json:
        report = {
            "scene": str(scene_path),
            "wrt": args.wrt,
            "gradient": args.gradient,
            "method": args.gradient,  # the former name of "gradient"
            "filter": args.filter,
            "spp": cam.spp,
            "width": cam.width,
            "height": cam.height,
            "depth": cam.depth,
            "key": args.key,
            "seed": args.key,  # the former name of "key"
            "output": str(written),
            "primal_output": str(written_primal),
            "seconds": time.perf_counter() - t_start,
            "compile_seconds": compile_s,
            "render_seconds": total_render - compile_s,
            "mean_derivative": float(np.mean(d_img, dtype=np.float64)),
            "mean_abs_derivative": float(np.mean(np.abs(d_img), dtype=np.float64)),
            "nonfinite_derivative_values": nonfinite,
            "device": device_kind(),
            "version": _version(),
        }
        print(json.dumps(report, indent=2), flush=True)
    else:
        unit = "per degree" if args.wrt == "fovy" else "per unit of focus distance"
        print(f"wrote {written} (d image / d {args.wrt}, {args.gradient}, {unit}; mean "
              f"{np.mean(d_img):.4g}, mean |d| {np.mean(np.abs(d_img)):.4g}) and {written_primal} "
              f"({cam.width}x{cam.height}, {cam.spp} spp, {total_render:.2f} s)", flush=True)
    return EXIT_OK


def _delegate(name: str, rest: list[str]) -> int:
    """``jaxpt bench ...`` / ``jaxpt check ...``: hand the remaining arguments to that module."""
    import importlib

    module = _DELEGATED[name]
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        _note(f"error: '{PROG} {name}' is not available: the module {module} is missing from this "
              "installation")
        return EXIT_FAILURE
    try:
        code = mod.main(list(rest))
    except SystemExit as e:  # its argparse's --help or usage error
        code = e.code if isinstance(e.code, int) or e.code is None else EXIT_USAGE
    return EXIT_OK if code is None else int(code)


def _normalise_argv(argv: list[str]) -> list[str]:
    """``jaxpt scene=FILE ...`` and ``jaxpt FILE ...`` mean ``jaxpt render ...``."""
    if argv and argv[0] not in _COMMANDS and argv[0] not in ("-h", "--help", "--version"):
        return ["render", *argv]
    return argv


_NEEDS_JAX = ("render", "converge", "grad", "bench", "check")


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (see the module docstring)."""
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C before or after a command's own handling
        _note("interrupted")
        return EXIT_INTERRUPTED


def _main(argv: list[str] | None) -> int:
    argv = _normalise_argv(list(sys.argv[1:] if argv is None else argv))
    if not argv:  # a bare ``jaxpt``: what it can do, not an 800x800 render of the default scene
        _parser().print_help(sys.stderr)
        _note("error: no command given (e.g. 'jaxpt render scene.txt', or 'jaxpt SCENE')")
        return EXIT_USAGE
    delegated = argv[0] in _DELEGATED
    if not delegated:
        parser = _parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:  # argparse has printed its message (or the help)
            return e.code if isinstance(e.code, int) else EXIT_USAGE
    command = argv[0] if delegated else args.command
    try:
        if command in _NEEDS_JAX:
            from ..parallel.distributed import use_cpu_cores

            try:
                use_cpu_cores()  # one CPU device per core, while JAX has not started (see --devices)
            except ValueError as e:
                raise UsageError(str(e)) from None
        if delegated:  # the rest of argv goes through unparsed
            return _delegate(argv[0], argv[1:])
        _api()
        with compilation_cache(getattr(args, "no_cache", True)) as cache:
            args.cache = cache
            return {"render": _render, "info": _info, "converge": _converge,
                    "grad": _grad}[command](args)
    except (SceneError, UsageError) as e:
        _note(f"error: {e}")
        return EXIT_USAGE
    except KeyboardInterrupt:
        _note("interrupted; nothing written")
        return EXIT_INTERRUPTED
    except EnvironmentProblem as e:
        _note(f"error: {e}")
        return EXIT_ENVIRONMENT
    except Exception as e:  # noqa: BLE001 -- the last line of defence: a message, not a traceback
        if os.environ.get("JAXPT_TRACEBACK"):
            traceback.print_exc()
        problem = _environment_problem(e)
        if problem is not None:
            _note(f"error: {problem}")
            return EXIT_ENVIRONMENT
        _note(f"error: unexpected {type(e).__name__}: {e}")
        if not os.environ.get("JAXPT_TRACEBACK"):
            _note("set JAXPT_TRACEBACK=1 to see the traceback")
        return EXIT_FAILURE


def _environment_problem(e: BaseException) -> str | None:
    """A one-line message for failures that come from the machine (exit status 3), else None."""
    if isinstance(e, MemoryError):
        return "out of memory" + (f" ({e})" if str(e) else "") + \
            ": try a smaller --resolution, --pool-size or --spp-per-pass"
    if "RESOURCE_EXHAUSTED" in str(e):  # XLA: the device ran out of memory
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        return f"the device ran out of memory ({first[:200]}): try a smaller --resolution or --pool-size"
    if isinstance(e, OSError):
        where = f" {e.filename!r}" if getattr(e, "filename", None) else ""
        if e.errno == errno.ENOSPC:
            return f"no space left on the device{where}"
        if e.errno == errno.EDQUOT:
            return f"disk quota exceeded{where}"
        if e.errno == errno.EROFS:
            return f"read-only file system{where}"
        if e.errno in (errno.EACCES, errno.EPERM):
            return f"permission denied{where}"
    return None


if __name__ == "__main__":
    sys.exit(main())
