"""Intel Embree for the mesh's ray queries on the CPU (nearest hit and any hit).

The wavefront's batches of rays are handed to Embree from inside the pass: a ``custom_vmap``
rule (as ``bvh.intersect_triangles_bvh`` has) sees the whole batch and makes one query of it,
by one of two paths with the same answers bit for bit:

- the FFI handler (the default): ``embree_ffi.cc``, an XLA FFI custom call that packs the rays
  that can hit anything into 16-wide packets (``WIDTH``; 1: ``rtcIntersect1`` per ray) and
  calls ``rtcIntersect16`` / ``rtcOccluded16`` on them from a few ``std::thread``s. The
  scene's handle is an input of the call, resolved in the handler's own registry (filled as
  scenes are built, emptied as they are released), so the program holds no host callback: one
  compiled pass serves every frame, and the program cache (``integrator.program_cache``)
  stores it.
- the host callback (``jax.pure_callback``), the reference and the fallback: the same packets
  packed in numpy and traced from a few Python threads (ctypes releases the GIL during each
  call). Programs with host callbacks are never stored by the program cache.

The handler is built on first use (the first Embree scene, never at import or where Embree is
not used) with the system C++ compiler (``$CXX``, else ``c++``, ``g++`` or ``clang++``) into
:func:`ffi_cache_dir` (``$XDG_CACHE_HOME/jaxpt/ffi``, else ``~/.cache/jaxpt/ffi``), under a
name keyed by its source, jaxlib's version and headers, the Embree library and the compiler
command, written under a temporary name and renamed; it links no Embree: this module hands it
the entry points of the ``libembree4`` it loaded. Where there is no compiler or the build or
load fails, the host callback answers (one debug-level log line); ``FFI = "off"``
(``JAXPT_EMBREE_FFI=0``) forces it, ``"on"`` requires the handler. The path is chosen when an
Embree scene is built and kept in the scene (``EmbreeNodes.ffi``, static, so it is part of a
compiled program's key).

Figures (``benchmarks/bench_embree.py``, the 2-core test machine, load average 2.5-3.7;
262 144 random rays at an icosphere, the raw query inside a jitted program, best of 3, timed
alternately): at 1 280 triangles the handler traces 4.7 M nearest / 6.2 M any-hit rays/s on
one thread against the callback's 2.5 M / 2.6 M (1.9x / 2.4x), 6.6 M / 10.2 M on two against
3.0 M / 3.0 M (2.6x / 3.4x); at 1.31 M triangles 1.46 M / 1.70 M against 1.04 M / 1.36 M on
one thread (1.4x / 1.25x), 1.75 M / 1.61 M against 1.23 M / 1.16 M on two (1.4x). The mesh
render (64x64, 16 spp): 2.2x the callback's samples/s at 1 280 triangles, 1.5x at 1.31 M.
Packets trace 0.93-1.24x the rays/s of the handler's ``rtcIntersect1`` loop (1.06x on average)
and run the callback's Embree code, so 16 is the default.
``jaxpt render scenes/mesh.txt --spp 4 --resolution 64x64`` run twice (load 2.4-3.1): the
first run compiles its pass in 3.6-7.4 s, the second loads it from the program cache in
0.23-0.34 s (2.7-3.4 s wall in all); on the callback path every run compiles it (3.7-4.2 s;
6.3-7.6 s wall).

Binding: the C API of the ``libembree4`` that the ``embreex`` wheel ships (``embreex>=4``, the
binding trimesh uses), called through ``ctypes`` and from the handler, because embreex's own
batch query (``EmbreeScene.run``: one ``rtcIntersect1`` per ray in a Cython loop, holding the
GIL) has no ``tnear`` (it counts t >= 0, so a ray would hit the surface it starts on) and
builds a 1.31 M-triangle scene in 2.9 s, against 0.7 s here.

What Embree returns is the hit triangle; the distance and barycentrics are then recomputed
in JAX by the watertight test of ``jaxpt.bvh`` on that one triangle (the test the XLA BVH
runs, so for the same triangle they are the same numbers bit for bit; Embree's own values are
kept only where that test rejects the triangle, a ray through an edge that Embree's robust test
accepted), and a ``custom_jvp`` differentiates that replay, so hit points, normals and their
derivatives are computed as with the XLA BVH (``shapes._surface_of_mesh``).

Robustness: the scene is built with ``RTC_SCENE_FLAG_ROBUST`` (Embree's watertight test, no
culling); rays count hits with ``tmin < t < tmax`` as the XLA BVH does (Embree counts
``tnear <= t <= tfar``: they are passed one float inside the interval); rays that cannot hit
anything (an empty interval, non-finite or zero direction) are never handed to Embree; spawn
offsets are unchanged (``shapes.offset_origin``, tmin 0).

Any hit (shadow rays): ``rtcOccluded16``, which reports only *whether* something lies in
(tmin, tmax): a blocked ray's result is ``t = tmin``, ``prim = -1`` (no particular triangle),
which every caller of an any-hit query reads as "blocked" (``wavefront.shadow_ray``).

Selection: ``build.build_scene`` builds an Embree scene instead of the XLA BVH when
:func:`use_embree` says so: by default (``MODE = "auto"``) when the default backend is the
CPU and the library loads; ``MODE = "off"`` (or ``JAXPT_EMBREE=0`` in the environment) keeps
the XLA BVH, ``"on"`` requires Embree. The triangles then keep their file order (no BVH
order), so an image matches the XLA BVH's statistically; :func:`with_embree` turns an XLA-BVH
scene into an Embree one with the BVH's order, whose images are the XLA BVH's bit for bit when
every hit is the same.

The Embree scene lives on the host, in a registry, under a random 31-bit handle that the
scene's ``Meshes.nodes`` (:class:`EmbreeNodes`) carries as an int32 array, so one compiled
pass serves every frame: it is built once per built scene (per frame), released when that
array is collected, and rebuilt from the triangles where a scene comes to another process
(``RenderSession`` calls :func:`prepare`).

Importing this module loads neither embreex nor Embree; both load on first use.
"""

from __future__ import annotations

import ctypes
import dataclasses
import glob
import hashlib
import importlib.util
import logging
import os
import platform
import secrets
import shlex
import shutil
import subprocess
import tempfile
import threading
import weakref
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import options
from ..scene import pytree_dataclass

MODE = os.environ.get("JAXPT_EMBREE", "auto").strip().lower()  # "auto", "on"/"1" or "off"/"0"
FFI = os.environ.get("JAXPT_EMBREE_FFI", "auto").strip().lower()  # "auto", "on"/"1" or "off"/"0"
PACKET = 16  # rays per Embree packet of the host callback: 4, 8 or 16 (rtcIntersect16)
WIDTH = 16  # rays per Embree call of the FFI handler: 1 (rtcIntersect1) or 16 (rtcIntersect16)
THREADS: int | None = None  # host threads per query (None: the CPUs this process may use; the
# callback reads it when it runs, the FFI handler's pass when it is traced)
logger = logging.getLogger(__name__)
_MIN_PACKETS_PER_THREAD = 64  # smaller queries run on one thread

_RTC_GEOMETRY_TYPE_TRIANGLE = 0
_RTC_BUFFER_TYPE_INDEX, _RTC_BUFFER_TYPE_VERTEX = 0, 1
_RTC_FORMAT_UINT3, _RTC_FORMAT_FLOAT3 = 0x5003, 0x9003
_RTC_SCENE_FLAG_ROBUST = 1 << 2
_RTC_BUILD_QUALITY = 1  # RTC_BUILD_QUALITY_MEDIUM (Embree's default)
_INVALID_ID = 0xFFFFFFFF
# RTCRayHit16 as 32-bit words, structure of arrays: RTCRay16 (org xyz, tnear, dir xyz, time,
# tfar, mask, id, flags), RTCHit16 (Ng xyz, u, v, primID, geomID, instID[1], instPrimID[1]).
_ROWS = 21
_ORG, _TNEAR, _DIR, _TIME, _TFAR, _MASK, _ID, _FLAGS = 0, 3, 4, 7, 8, 9, 10, 11
_U, _V, _PRIM, _GEOM = 15, 16, 17, 18


@pytree_dataclass
class EmbreeNodes:
    """``Meshes.nodes`` of a scene whose mesh is traced by Embree: the handle (int32 array of
    shape ()) of its Embree scene in this module's registry, and (static) whether the pass
    queries it through the FFI handler (True) or the host callback."""

    handle: jax.Array
    ffi: bool = dataclasses.field(default=False, metadata={"static": True})


# ----------------------------------------------------------------------------- the library

_LIB: list = []  # [ctypes.CDLL] once loaded, [None] when it cannot be
_DEVICE: list = []
_LOCK = threading.Lock()


def _library_candidates() -> list[str]:
    env = os.environ.get("JAXPT_EMBREE_LIB")
    if env:
        return [env]
    spec = importlib.util.find_spec("embreex")
    if spec is None or not spec.submodule_search_locations:
        return []
    pkg = list(spec.submodule_search_locations)[0]
    site = os.path.dirname(pkg)
    pats = [os.path.join(site, "embreex.libs", "*embree4*"), os.path.join(pkg, ".dylibs", "*embree4*"),
            os.path.join(pkg, "*embree4*"), os.path.join(site, "embreex.libs", "*embree*")]
    out = []
    for p in pats:
        out += [f for f in sorted(glob.glob(p)) if not f.endswith((".a", ".lib")) and f not in out]
    return out


def _declare(lib) -> None:
    vp, u32, sz, i32 = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t, ctypes.c_int
    sig = {
        "rtcNewDevice": (vp, [ctypes.c_char_p]),
        "rtcGetDeviceError": (i32, [vp]),
        "rtcNewScene": (vp, [vp]),
        "rtcSetSceneFlags": (None, [vp, i32]),
        "rtcSetSceneBuildQuality": (None, [vp, i32]),
        "rtcNewGeometry": (vp, [vp, i32]),
        "rtcSetNewGeometryBuffer": (vp, [vp, i32, u32, i32, sz, sz]),
        "rtcCommitGeometry": (None, [vp]),
        "rtcAttachGeometry": (u32, [vp, vp]),
        "rtcReleaseGeometry": (None, [vp]),
        "rtcCommitScene": (None, [vp]),
        "rtcReleaseScene": (None, [vp]),
    }
    for w in (4, 8, 16):
        sig[f"rtcIntersect{w}"] = sig[f"rtcOccluded{w}"] = (None, [vp, vp, vp, vp])
    for name, (res, args) in sig.items():
        f = getattr(lib, name)
        f.restype, f.argtypes = res, args


def _lib():
    """The Embree 4 library (ctypes), or None where it cannot be loaded."""
    with _LOCK:
        if not _LIB:
            lib = None
            for path in _library_candidates():
                try:
                    cand = ctypes.CDLL(path)
                    _declare(cand)
                except (OSError, AttributeError):
                    continue
                lib = cand
                break
            _LIB.append(lib)
        return _LIB[0]


def available() -> bool:
    """Whether Embree can be used: embreex (>= 4) is installed and its library loads."""
    return _lib() is not None


def use_embree() -> bool:
    """Whether ``build_scene`` traces meshes with Embree (see ``MODE``)."""
    mode = options.switch("JAXPT_EMBREE", MODE, {"xla": "off", "bvh": "off"})
    if mode == "off":
        return False
    if mode == "on":
        if not available():
            raise RuntimeError("Embree was asked for (jaxpt.kernels.embree.MODE / JAXPT_EMBREE) but "
                               "cannot be loaded; pip install 'jaxpt[embree]' (embreex >= 4)")
        return True
    return jax.default_backend() == "cpu" and available()


def _device():
    lib = _lib()
    if lib is None:
        raise RuntimeError("Embree is not available (pip install 'jaxpt[embree]')")
    with _LOCK:
        if not _DEVICE:
            dev = lib.rtcNewDevice(None)
            if not dev:
                raise RuntimeError("rtcNewDevice failed")
            _DEVICE.append(dev)
        return lib, _DEVICE[0]


# ----------------------------------------------------------------------------- the FFI handler

_SOURCE = Path(__file__).with_name("embree_ffi.cc")
_TARGET_NAME = "jaxpt_embree_query"
_FFI_VERSION = 1  # jaxpt_embree_ffi_version() of embree_ffi.cc
_FFI: list = []  # [ctypes.CDLL] once built and loaded, [None] where it cannot be
_FFI_ERROR: list = []  # why it cannot be
_TARGET: list = []  # the library registered as the XLA target in this process (once: XLA keeps it)
_FFI_LOCK = threading.Lock()


def ffi_cache_dir() -> Path:
    """Where the handler is built: ``$XDG_CACHE_HOME/jaxpt/ffi``, else ``~/.cache/jaxpt/ffi``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxpt" / "ffi"


def _compiler() -> list[str]:
    cxx = os.environ.get("CXX")
    if cxx:
        return shlex.split(cxx)
    for name in ("c++", "g++", "clang++"):
        found = shutil.which(name)
        if found:
            return [found]
    raise FileNotFoundError("no C++ compiler (c++, g++, clang++ or $CXX)")


def _build_ffi(embree_path: str) -> Path:
    """The handler's shared library, compiled (once per source, jaxlib and Embree library) into
    :func:`ffi_cache_dir`; written under a temporary name and renamed, so a reader never sees
    half a file."""
    import jaxlib

    cmd = _compiler() + ["-O2", "-std=c++17", "-shared", "-fPIC", "-pthread", "-w",
                         "-I", jax.ffi.include_dir()]
    src = _SOURCE.read_bytes()
    h = hashlib.sha256(repr((src, jaxlib.__version__, jax.ffi.include_dir(), os.path.realpath(embree_path),
                             cmd, platform.machine())).encode()).hexdigest()[:20]
    out = ffi_cache_dir() / f"embree_ffi-{h}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=".tmp-embree_ffi-", suffix=".so")
    os.close(fd)
    try:
        r = subprocess.run(cmd + [str(_SOURCE), "-o", tmp], capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def _load_ffi():
    """Build, load and register the handler: the library, handed Embree's entry points and
    every scene built so far."""
    if _TARGET:
        return _TARGET[0]
    emb = _lib()
    if emb is None:
        raise RuntimeError("Embree is not available")
    path = _build_ffi(emb._name)
    try:
        so = ctypes.CDLL(str(path))
    except OSError:  # a library that does not load here (another machine's): built again
        path.unlink(missing_ok=True)
        so = ctypes.CDLL(str(_build_ffi(emb._name)))
    if so.jaxpt_embree_ffi_version() != _FFI_VERSION:
        raise RuntimeError("a handler of another version")
    vp = ctypes.c_void_p
    so.jaxpt_embree_init.argtypes = [vp] * 6
    so.jaxpt_embree_init.restype = None
    so.jaxpt_embree_register.argtypes = [ctypes.c_int32, vp]
    so.jaxpt_embree_register.restype = None
    so.jaxpt_embree_unregister.argtypes = [ctypes.c_int32]
    so.jaxpt_embree_unregister.restype = None
    entry = ("rtcIntersect1", "rtcOccluded1", "rtcIntersect16", "rtcOccluded16", "rtcRetainScene",
             "rtcReleaseScene")
    so.jaxpt_embree_init(*(ctypes.cast(getattr(emb, f), vp) for f in entry))
    jax.ffi.register_ffi_target(_TARGET_NAME, jax.ffi.pycapsule(so.jaxpt_embree_query), platform="cpu")
    _TARGET.append(so)
    return so


def _ffi():
    """The FFI handler's library (ctypes), built on first use, or None where it cannot be
    (no compiler, a failed build or load: then the host callback answers, as it does with
    ``FFI = "off"``)."""
    with _FFI_LOCK:
        if not _FFI:
            try:
                so = _load_ffi()
            except Exception as e:  # noqa: BLE001 -- any failure: the host callback instead
                logger.debug("jaxpt: Embree's FFI handler is not available (%s: %s); the host "
                             "callback answers", type(e).__name__, e)
                _FFI_ERROR[:] = [f"{type(e).__name__}: {e}"]
                so = None
            _FFI.append(so)
            if so is not None:
                with _LOCK:
                    scenes = list(_REGISTRY.items())
                for h, sc in scenes:
                    so.jaxpt_embree_register(h, sc.ptr)
        return _FFI[0]


def use_ffi() -> bool:
    """Whether Embree scenes built now are queried through the FFI handler (see ``FFI``):
    by default where the default backend is the CPU (the handler is the CPU's) and it builds
    and loads; ``FFI = "off"`` (``JAXPT_EMBREE_FFI=0``) keeps the host callback, ``"on"``
    requires the handler."""
    mode = options.switch("JAXPT_EMBREE_FFI", FFI)
    if mode == "off" or (mode == "auto" and jax.default_backend() != "cpu"):
        return False
    ok = _ffi() is not None
    if mode == "on" and not ok:
        raise RuntimeError("Embree's FFI handler was asked for (jaxpt.kernels.embree.FFI / "
                           f"JAXPT_EMBREE_FFI) but cannot be built: {(_FFI_ERROR or ['?'])[0]}")
    return ok


# ----------------------------------------------------------------------------- scenes

class _Scene:
    """One committed Embree scene of F triangles (one geometry: its own vertex and index
    buffers, three vertices per triangle, so primID = triangle index)."""

    def __init__(self, tris: np.ndarray):
        lib, dev = _device()
        tv = np.ascontiguousarray(np.asarray(tris, np.float32).reshape(-1, 9))
        F = tv.shape[0]
        self.n_tris = F
        self._lib = lib
        self.ptr = None
        if F == 0:
            return
        sc = lib.rtcNewScene(dev)
        lib.rtcSetSceneFlags(sc, _RTC_SCENE_FLAG_ROBUST)
        lib.rtcSetSceneBuildQuality(sc, _RTC_BUILD_QUALITY)
        g = lib.rtcNewGeometry(dev, _RTC_GEOMETRY_TYPE_TRIANGLE)
        # one vertex more than used: Embree may read 16 bytes at the last one
        vb = lib.rtcSetNewGeometryBuffer(g, _RTC_BUFFER_TYPE_VERTEX, 0, _RTC_FORMAT_FLOAT3, 12, 3 * F + 1)
        ib = lib.rtcSetNewGeometryBuffer(g, _RTC_BUFFER_TYPE_INDEX, 0, _RTC_FORMAT_UINT3, 12, F)
        if not vb or not ib:
            raise RuntimeError(f"Embree could not allocate the buffers of {F} triangles "
                               f"(error {lib.rtcGetDeviceError(dev)})")
        np.ctypeslib.as_array((ctypes.c_float * (9 * F)).from_address(vb))[:] = tv.reshape(-1)
        ids = np.ctypeslib.as_array((ctypes.c_uint32 * (3 * F)).from_address(ib))
        ids[:] = np.arange(3 * F, dtype=np.uint32)
        lib.rtcCommitGeometry(g)
        lib.rtcAttachGeometry(sc, g)
        lib.rtcReleaseGeometry(g)
        lib.rtcCommitScene(sc)
        err = lib.rtcGetDeviceError(dev)
        if err:
            lib.rtcReleaseScene(sc)
            raise RuntimeError(f"Embree scene build failed (error {err})")
        self.ptr = sc

    def release(self):
        if self.ptr:
            self._lib.rtcReleaseScene(self.ptr)
            self.ptr = None


_REGISTRY: dict[int, _Scene] = {}
BUILDS = [0]  # Embree scenes built in this process (tests count them)


def _register(handle: int, tris) -> bool:
    """Build the scene of ``tris`` under ``handle`` (here and in the FFI handler's registry);
    returns :func:`use_ffi`."""
    sc = _Scene(tris)
    ffi = use_ffi()
    with _LOCK:
        old = _REGISTRY.pop(handle, None)
        _REGISTRY[handle] = sc
        BUILDS[0] += 1
    if _FFI and _FFI[0] is not None:
        _FFI[0].jaxpt_embree_register(handle, sc.ptr)
    if old is not None:
        old.release()
    return ffi


def _release(handle: int) -> None:
    with _LOCK:
        sc = _REGISTRY.pop(handle, None)
    if _FFI and _FFI[0] is not None:
        _FFI[0].jaxpt_embree_unregister(handle)
    if sc is not None:
        sc.release()


def build(tris) -> EmbreeNodes:
    """The Embree scene of the (F, 3, 3) triangles (triangle i = primID i), registered under a
    fresh handle, and the :class:`EmbreeNodes` that names it (released with its handle array),
    queried through the FFI handler where :func:`use_ffi`."""
    with _LOCK:
        while True:
            h = secrets.randbits(31)
            if h not in _REGISTRY:
                break
    ffi = _register(h, tris)
    arr = jnp.asarray(h, jnp.int32)
    weakref.finalize(arr, _release, h)
    return EmbreeNodes(handle=arr, ffi=ffi)


def device_meshes(tris):
    """(nodes, device triangles, order) for ``build.mesh_accelerator``: the Embree scene of the
    world-space (F, 3, 3) triangles in their own order (order = identity)."""
    from .bvh import triangles_from_array

    tv = np.asarray(tris, np.float32)
    return build(tv), triangles_from_array(tv), np.arange(len(tv))


def _tris_array(tris) -> np.ndarray:
    return np.stack([np.asarray(tris.v0, np.float32), np.asarray(tris.v1, np.float32),
                     np.asarray(tris.v2, np.float32)], axis=1)


def for_triangles(tris) -> EmbreeNodes:
    """:func:`build` of ``bvh.Triangles`` (v0, v1, v2 (F, 3) each), triangle i = primID i."""
    return build(_tris_array(tris))


def with_embree(scene):
    """``scene`` with its mesh traced by Embree, triangles in the order they have (a scene
    built for the XLA BVH keeps the BVH's order, so every index and table stays valid)."""
    m = scene.meshes
    if m is None or isinstance(m.nodes, EmbreeNodes):
        return scene
    return dataclasses.replace(scene, meshes=dataclasses.replace(m, nodes=for_triangles(m.tris)))


def prepare(scene) -> None:
    """Make sure this process has the Embree scene of ``scene``'s mesh (a scene unpickled in a
    worker process names a handle of another process: it is rebuilt from the triangles)."""
    m = getattr(scene, "meshes", None)
    if m is None or not isinstance(m.nodes, EmbreeNodes):
        return
    h = int(np.asarray(m.nodes.handle))
    if h not in _REGISTRY:
        _register(h, _tris_array(m.tris))


# ----------------------------------------------------------------------------- queries

_POOL: list = []


def _threads() -> int:
    if THREADS is not None:
        return max(1, int(THREADS))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _pool(n: int):
    from concurrent.futures import ThreadPoolExecutor

    with _LOCK:
        if not _POOL or _POOL[0][0] != n:
            _POOL[:] = [(n, ThreadPoolExecutor(n, thread_name_prefix="jaxpt-embree"))]
        return _POOL[0][1]


def _aligned(shape, dtype) -> np.ndarray:
    """A zeroed array whose data starts on a 64-byte boundary (Embree's packets and masks)."""
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.zeros(n + 64, np.uint8)
    off = (-raw.ctypes.data) % 64
    return raw[off:off + n].view(dtype).reshape(shape)


def query(handle: int, o, d, tmin, tmax, any_hit: bool = False):
    """Embree's answer for the rays ``o + t d`` (o, d (N, 3); tmin, tmax (N,)), hits with
    tmin < t < tmax: ``(t, prim, u, v)`` (t inf and prim -1 on a miss; u, v barycentrics of v1,
    v2), or for ``any_hit`` the bool (N,) "some triangle lies in (tmin, tmax)"."""
    o = np.asarray(o, np.float32).reshape(-1, 3)
    d = np.asarray(d, np.float32).reshape(-1, 3)
    N = o.shape[0]
    tmin = np.broadcast_to(np.asarray(tmin, np.float32), (N,))
    tmax = np.broadcast_to(np.asarray(tmax, np.float32), (N,))
    sc = _REGISTRY.get(int(handle))
    if sc is None:
        raise RuntimeError(f"no Embree scene {int(handle)} in this process "
                           "(jaxpt.kernels.embree.prepare(scene) builds it)")
    ok = (np.all(np.isfinite(o), axis=1) & np.all(np.isfinite(d), axis=1) & np.any(d != 0, axis=1)
          & (tmax > tmin) & ~np.isnan(tmin))
    if sc.ptr is None:
        ok[:] = False
    idx = np.flatnonzero(ok)
    n = idx.size
    occluded = np.zeros(N, bool)
    t = np.full(N, np.inf, np.float32)
    prim = np.full(N, -1, np.int32)
    u = np.zeros(N, np.float32)
    v = np.zeros(N, np.float32)
    if n == 0:
        return occluded if any_hit else (t, prim, u, v)
    W = PACKET
    npk = -(-n // W)
    buf = _aligned((npk, _ROWS, W), np.float32)
    bi = buf.view(np.uint32)
    valid = _aligned((npk, W), np.int32)
    valid.reshape(-1)[:n] = -1

    def put(row, x, pad):  # padding lanes: masked off, but well-formed
        col = np.full(npk * W, pad, np.float32)
        col[:n] = x
        buf[:, row, :] = col.reshape(npk, W)

    for j in range(3):
        put(_ORG + j, o[idx, j], 0.0)
        put(_DIR + j, d[idx, j], 1.0)
    # Embree: tnear <= t, ours tmin < t; a denormal tnear may count as 0 (t = 0: the origin's own surface)
    lo = np.nextafter(tmin[idx], np.float32(np.inf))
    put(_TNEAR, np.where(tmin[idx] >= 0, np.maximum(lo, np.finfo(np.float32).tiny), lo), 0.0)
    put(_TFAR, np.nextafter(tmax[idx], np.float32(-np.inf)), -np.inf)  # Embree: t <= tfar; ours t < tmax
    for row in (_MASK, _GEOM, _PRIM):
        bi[:, row, :] = _INVALID_ID
    lib = sc._lib
    fn = getattr(lib, f"rtcOccluded{W}" if any_hit else f"rtcIntersect{W}")
    base, step = buf.ctypes.data, _ROWS * W * 4
    vbase, vstep = valid.ctypes.data, W * 4
    scene_ptr = sc.ptr

    def work(lo, hi):
        for k in range(lo, hi):
            fn(vbase + k * vstep, scene_ptr, base + k * step, None)

    nt = min(_threads(), max(1, npk // _MIN_PACKETS_PER_THREAD))
    if nt == 1:
        work(0, npk)
    else:
        cuts = np.linspace(0, npk, 4 * nt + 1).astype(int)
        list(_pool(nt).map(lambda ab: work(*ab), zip(cuts[:-1], cuts[1:], strict=True)))
    if any_hit:  # Embree sets tfar to -inf for an occluded ray
        occluded[idx] = buf[:, _TFAR, :].reshape(-1)[:n] == -np.inf
        return occluded
    hit = bi[:, _GEOM, :].reshape(-1)[:n] != _INVALID_ID
    hi_ = idx[hit]
    t[hi_] = buf[:, _TFAR, :].reshape(-1)[:n][hit]
    prim[hi_] = bi[:, _PRIM, :].reshape(-1)[:n][hit].astype(np.int32)
    u[hi_] = buf[:, _U, :].reshape(-1)[:n][hit]
    v[hi_] = buf[:, _V, :].reshape(-1)[:n][hit]
    return t, prim, u, v


def _host(handle, o, d, tmax, tmin, *, any_hit: bool):
    """The callback: any leading shape (``vmap_method="broadcast_all"``)."""
    handle, o, d, tmax, tmin = (np.asarray(x) for x in (handle, o, d, tmax, tmin))
    lead = tmax.shape
    # (a handle batched with the rays has their leading dimensions)
    hs = np.broadcast_to(handle.reshape(handle.shape + (1,) * (len(lead) - handle.ndim)), lead).reshape(-1) \
        if handle.size > 1 else None
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    tmax, tmin = tmax.reshape(-1), tmin.reshape(-1)
    N = tmax.shape[0]
    t = np.full(N, np.inf, np.float32)
    prim = np.full(N, -1, np.int32)
    u = np.zeros(N, np.float32)
    v = np.zeros(N, np.float32)
    groups = [(int(handle.reshape(-1)[0]), slice(None))] if hs is None or np.all(hs == hs[0]) else \
        [(int(h), hs == h) for h in np.unique(hs)]
    for h, sel in groups:
        if any_hit:
            occ = query(h, o[sel], d[sel], tmin[sel], tmax[sel], any_hit=True)
            t[sel] = np.where(occ, tmin[sel], np.inf)
        else:
            t[sel], prim[sel], u[sel], v[sel] = query(h, o[sel], d[sel], tmin[sel], tmax[sel])
    return tuple(x.reshape(lead) for x in (t, prim, u, v))


def _callback(handle, o, d, tmax, tmin, any_hit: bool, ffi: bool):
    """Embree's (t, prim, u, v) of a batch of rays (o, d (P, 3); tmax, tmin (P,)): the FFI
    handler's custom call, or the host callback."""
    P = o.shape[0]
    shapes = (jax.ShapeDtypeStruct((P,), jnp.float32), jax.ShapeDtypeStruct((P,), jnp.int32),
              jax.ShapeDtypeStruct((P,), jnp.float32), jax.ShapeDtypeStruct((P,), jnp.float32))
    if ffi:
        call = jax.ffi.ffi_call(_TARGET_NAME, shapes, vmap_method="broadcast_all")
        return call(handle, o, d, tmax, tmin, any_hit=np.int64(any_hit),
                    threads=np.int64(THREADS or 0), width=np.int64(WIDTH))
    return jax.pure_callback(partial(_host, any_hit=any_hit), shapes, handle, o, d, tmax, tmin,
                             vmap_method="broadcast_all")


def _replay(tris, prim, o, d):
    """The watertight test of ``jaxpt.bvh`` of ONE ray against triangle ``prim``: (ok, t, b1, b2)."""
    from .bvh import _components, _prepare_ray, _watertight

    i = jnp.maximum(prim, 0)
    corners = tuple(tuple(c[i] for c in corner) for corner in _components(tris))
    inf = jnp.float32(jnp.inf)
    return _watertight(_prepare_ray(o, d), corners, -inf, inf)


def _refine(tris, o, d, tmin, raw, any_hit: bool):
    """One ray's (t, prim, b1, b2) from Embree's ``raw`` answer: the hit triangle's distance and
    barycentrics from the watertight test (Embree's where that test rejects it)."""
    t_e, prim, u_e, v_e = raw
    if any_hit:
        return t_e, prim, jnp.zeros_like(u_e), jnp.zeros_like(v_e)
    ok, th, b1, b2 = _replay(tris, prim, o, d)
    hit = prim >= 0
    use = hit & ok
    return (jnp.where(use, th, t_e), prim, jnp.where(use, b1, jnp.where(hit, u_e, 0.0)),
            jnp.where(use, b2, jnp.where(hit, v_e, 0.0)))


def _make_nearest(any_hit: bool, ffi: bool):
    @jax.custom_batching.custom_vmap
    def raw_one(handle, o, d, tmax, tmin):
        return tuple(x[0] for x in _callback(handle, o[None], d[None], tmax[None], tmin[None], any_hit, ffi))

    @raw_one.def_vmap
    def raw_vmap(axis_size, in_batched, handle, o, d, tmax, tmin):
        hb, ob, db, xb, mb = in_batched
        if hb:
            raise NotImplementedError("a batch of Embree scenes: vmap over rays only")

        def full(x, b):
            return x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)

        out = _callback(handle, full(o, ob), full(d, db), full(tmax, xb), full(tmin, mb), any_hit, ffi)
        return out, (True,) * 4

    def primal(handle, tris, o, d, tmax, tmin):
        raw = raw_one(handle, o, d, tmax, tmin)
        return _refine(tris, o, d, tmin, raw, any_hit)

    @jax.custom_jvp
    def nearest(handle, tris, o, d, tmax, tmin):
        return primal(handle, tris, o, d, tmax, tmin)

    @nearest.defjvp
    def nearest_jvp(primals, tangents):
        """As ``bvh``'s: the hit triangle's test replayed and differentiated (the query itself is
        piecewise constant and is never differentiated)."""
        handle, tris, o, d, tmax, tmin = primals
        out = nearest(handle, tris, o, d, tmax, tmin)
        t, prim, b1, b2 = out
        zero = jnp.zeros_like(t)
        f0 = np.zeros(np.shape(prim), jax.dtypes.float0)
        if any_hit:
            return out, (zero, f0, zero, zero)

        def replay(tris, o, d):
            _, th, hb1, hb2 = _replay(tris, prim, o, d)
            return th, hb1, hb2

        _, (dt, db1, db2) = jax.jvp(replay, (tris, o, d), (tangents[1], tangents[2], tangents[3]))
        hit = prim >= 0
        return out, (jnp.where(hit, dt, zero), f0, jnp.where(hit, db1, zero), jnp.where(hit, db2, zero))

    return nearest


_NEAREST = {(a, f): _make_nearest(a, f) for a in (False, True) for f in (False, True)}


def intersect_triangles_embree(nodes: EmbreeNodes, tris, o, d, tmax=jnp.inf, tmin=0.0, any_hit: bool = False):
    """``bvh.intersect_triangles_bvh`` (ONE ray, the same outputs; vmap it over rays) answered by
    Embree (the FFI handler where ``nodes.ffi`` and it loads here, else the host callback).
    ``any_hit``: t = tmin and prim = -1 for a ray blocked in (tmin, tmax)."""
    f32 = jnp.float32
    ffi = bool(nodes.ffi) and use_ffi()
    return _NEAREST[bool(any_hit), ffi](nodes.handle, tris, jnp.asarray(o, f32), jnp.asarray(d, f32),
                                        jnp.asarray(tmax, f32), jnp.asarray(tmin, f32))


def intersect_triangles(nodes, tris, o, d, tmax=jnp.inf, tmin=0.0, any_hit: bool = False):
    """The mesh's nearest (or any) hit of one ray by whichever intersector ``nodes`` is for:
    Embree (:class:`EmbreeNodes`), the Pallas kernel (``pallas_bvh.PallasNodes``) or the XLA BVH
    (``bvh.BVHNodes``)."""
    if isinstance(nodes, EmbreeNodes):
        return intersect_triangles_embree(nodes, tris, o, d, tmax=tmax, tmin=tmin, any_hit=any_hit)
    from .pallas_bvh import PallasNodes, intersect_triangles_pallas

    if isinstance(nodes, PallasNodes):  # the fused Pallas kernel (GPU)
        return intersect_triangles_pallas(nodes, tris, o, d, tmax=tmax, tmin=tmin, any_hit=any_hit)
    from .bvh import intersect_triangles_bvh

    return intersect_triangles_bvh(nodes, tris, o, d, tmax=tmax, tmin=tmin, any_hit=any_hit)
