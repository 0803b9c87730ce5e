"""A cache of compiled pass programs, as executables: a hit loads the program without tracing,
lowering or hashing it.

JAX's persistent compilation cache keys an entry by a hash of the lowered module, so a hit
still traces the pass (0.5-0.7 s for the seed scene on the 2-core EPYC CPU), lowers it to StableHLO
(0.2-0.3 s) and hashes it before it loads the executable (0.25 s): about 1-1.3 s. This cache
keys the executable by everything that determines the program instead, computed in a few
milliseconds from what the caller has in hand:

- the program's name and its static configuration (``repr`` of the frozen ``PassConfig``);
- the structure of its arguments (``str`` of the pytree definition, which holds the scene's
  static ``Features`` and every static field) and each leaf's type, shape, dtype, weak type
  and sharding;
- a digest of jaxpt's own source (every ``.py`` and ``.cc`` file of the package), so that
  editing or upgrading jaxpt changes every key;
- the versions of Python, JAX, jaxlib and NumPy; the backend, its platform version, device
  kind and count and the default device; on a CPU the processor's model and feature flags;
- every JAX configuration value (except logging and cache settings) and the environment
  variables that steer XLA (``XLA_*``) or jaxpt's tracing (``JAXPT_EMBREE*``); the XLA
  compiler options the program is compiled with.

An entry is ``MAGIC``, the SHA-256 of its payload and the payload: a pickle of the key, the
argument structure, the serialized executable (``jax.experimental.serialize_executable``) and
the output tree. An entry that is truncated, corrupt, written under another key or fails to
load is ignored: the program is then compiled (``_compiled_afresh`` says why JAX's own cache
is bypassed for it) and the entry rewritten. A loaded program that fails its first pass has its
entry removed (``discard``). Programs with host callbacks (Embree mesh scenes queried through
``jax.pure_callback``, where Embree's FFI handler cannot be built), effects or constants kept
alive by the process are never stored: their executables point into the process that built
them. (The FFI handler's custom call names its target; the scene is a runtime input.)

Entries are pickles, loaded with the same trust as JAX's own cache: the directory is the
user's. The cache is off unless ``active(directory)`` is in effect: the command line turns it
on in its cache directory (``$JAXPT_CACHE_DIR/programs``); the library never does.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import logging
import os
import pickle
import platform
import sys
import tempfile
from pathlib import Path

FORMAT = 1  # bump when the entry layout or the key's contents change
MAGIC = b"JAXPT-PROGRAM\x00"
_DIR: list[Path | None] = [None]
logger = logging.getLogger(__name__)

# JAX options that do not change the program: logging and the caches themselves.
_CONFIG_IGNORED = ("cache", "log", "traceback", "monitoring")


@contextlib.contextmanager
def active(directory):
    """Within this context, ``compile_program`` keeps executables in ``directory`` (None: off)."""
    saved = _DIR[0]
    _DIR[0] = None if directory is None else Path(directory)
    try:
        yield
    finally:
        _DIR[0] = saved


def directory() -> Path | None:
    return _DIR[0]


@functools.lru_cache(maxsize=None)
def source_digest() -> str:
    """SHA-256 of jaxpt's source (paths and contents of its Python and C++ files), computed once
    per process."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for p in sorted([*root.rglob("*.py"), *root.rglob("*.cc")]):
        h.update(str(p.relative_to(root)).encode() + b"\x00")
        h.update(p.read_bytes() + b"\x00")
    return h.hexdigest()


@functools.lru_cache(maxsize=None)
def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln.strip() for ln in f if ln.startswith(("model name", "flags"))][:2]
    except OSError:
        lines = []
    return "|".join(lines) or platform.processor() or platform.machine()


def _config_items() -> list:
    import jax

    values = jax.config.values  # raises on a JAX without it: then nothing is cached
    return sorted((k, repr(v)) for k, v in values.items()
                  if not any(w in k for w in _CONFIG_IGNORED))


def _leaf_signature(x) -> tuple:
    import numpy as np

    dtype = getattr(x, "dtype", None)
    return (type(x).__name__, tuple(np.shape(x)), str(dtype if dtype is not None else np.result_type(x)),
            bool(getattr(x, "weak_type", isinstance(x, (int, float, complex)))),
            repr(getattr(x, "sharding", None)))


def key(name: str, static, args: tuple, options: dict | None) -> str:
    """The hex key of the program ``name`` with static configuration ``static`` on ``args``."""
    import jax
    import jaxlib
    import numpy as np

    leaves, treedef = jax.tree_util.tree_flatten(args)
    dev = jax.devices()[0]
    parts = [
        ("format", FORMAT), ("program", name), ("static", repr(static)), ("tree", str(treedef)),
        ("leaves", [_leaf_signature(x) for x in leaves]), ("jaxpt", source_digest()),
        ("python", sys.version), ("jax", jax.__version__), ("jaxlib", jaxlib.__version__),
        ("numpy", np.__version__),
        ("backend", dev.platform, getattr(dev.client, "platform_version", ""),
         getattr(dev, "device_kind", ""), jax.device_count(), dev.id),
        ("cpu", _cpu_signature() if dev.platform == "cpu" else ""),
        ("config", _config_items()),
        ("env", sorted((k, v) for k, v in os.environ.items()
                       if k.startswith("XLA_") or k.startswith("JAXPT_EMBREE"))),
        ("options", sorted((options or {}).items())),
    ]
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def _path(d: Path, name: str, k: str) -> Path:
    return d / f"{name}-{k}.bin"


def _storable(lowered) -> bool:
    """Whether the executable of ``lowered`` stands on its own (no host callbacks, effects or
    objects the process keeps alive for it)."""
    args = getattr(getattr(lowered, "_lowering", None), "compile_args", None)
    if not isinstance(args, dict) or "host_callbacks" not in args:
        return False  # a JAX whose lowering this module cannot inspect: store nothing
    return not (args.get("host_callbacks") or args.get("keepalive") or args.get("ordered_effects")
                or args.get("unordered_effects") or args.get("const_args"))


def load(path: Path, k: str, args: tuple, devices: list):
    """The executable stored at ``path`` under key ``k``, loaded onto ``devices``, or None."""
    import jax
    from jax.experimental import serialize_executable as se

    try:
        data = path.read_bytes()
    except OSError:
        return None
    try:
        head = len(MAGIC)
        if data[:head] != MAGIC or hashlib.sha256(data[head + 32:]).digest() != data[head:head + 32]:
            raise ValueError("not an entry, or a corrupt one")
        entry = pickle.loads(data[head + 32:])
        if entry.get("key") != k:
            raise ValueError("written under another key")
        in_tree = jax.tree_util.tree_structure((args, {}))
        if entry.get("in_tree") != str(in_tree):
            raise ValueError("another argument structure")
        try:
            return se.deserialize_and_load(entry["executable"], in_tree, entry["out_tree"],
                                           execution_devices=list(devices))
        except TypeError:  # an older JAX: no execution_devices
            return se.deserialize_and_load(entry["executable"], in_tree, entry["out_tree"])
    except Exception as e:  # noqa: BLE001 -- any failure is a miss: compile instead
        logger.warning("jaxpt program cache: ignoring %s (%s: %s)", path, type(e).__name__, e)
        return None


def store(path: Path, k: str, lowered, compiled) -> bool:
    """Write ``compiled`` (from ``lowered``) at ``path`` under key ``k``, atomically; False
    when it cannot be stored (nothing is then written)."""
    if not _storable(lowered):
        return False
    try:
        from jax.experimental import serialize_executable as se

        executable, in_tree, out_tree = se.serialize(compiled)
        with io.BytesIO() as buf:
            pickle.dump({"key": k, "in_tree": str(in_tree), "executable": executable,
                         "out_tree": out_tree}, buf, protocol=pickle.HIGHEST_PROTOCOL)
            payload = buf.getvalue()
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".bin")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(MAGIC + hashlib.sha256(payload).digest() + payload)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        return True
    except Exception as e:  # noqa: BLE001 -- the program still runs; it is only not cached
        logger.warning("jaxpt program cache: cannot store %s (%s: %s)", path, type(e).__name__, e)
        return False


def compile_program(fn, name: str, args: tuple, static: dict, options: dict | None, devices: list,
                    salt=()):
    """``fn.lower(*args, **static).compile(options)``, or the same executable from the cache
    (when ``active``), run on ``devices`` (in the order the program assigns them). ``salt``:
    whatever else determines the program (what ``fn`` closes over). Returns (compiled, loaded):
    ``loaded`` is True when it came from this cache (nothing traced or lowered), False when it
    was compiled, None when the cache is off (or the process is one of several)."""
    import jax

    d = _DIR[0] if jax.process_count() == 1 else None
    k = None
    if d is not None:
        try:
            k = key(name, (tuple(sorted(static.items())), salt, tuple(x.id for x in devices)),
                    args, options)
        except Exception as e:  # noqa: BLE001 -- no key (another JAX): no cache
            logger.warning("jaxpt program cache: off (%s: %s)", type(e).__name__, e)
        if k is not None:
            path = _path(d, name, k)
            compiled = _LOADED.get((d, k), (None,))[0]
            if compiled is None:
                compiled = load(path, k, args, devices)
            if compiled is not None:
                _remember((d, k), compiled, path)
                return compiled, True
    lowered = fn.lower(*args, **static)
    if k is None:
        return lowered.compile(options), None
    with _compiled_afresh() as afresh:
        compiled = lowered.compile(options)
    if afresh() and store(path, k, lowered, compiled):
        _remember((d, k), compiled, path)
    return compiled, False


def discard(compiled) -> bool:
    """Remove the entry ``compiled`` was loaded from or stored as (it failed to run): the next
    process compiles the program again. False when it came from no entry."""
    for k, (c, path) in list(_LOADED.items()):
        if c is compiled:
            del _LOADED[k]
            with contextlib.suppress(OSError):
                path.unlink()
            logger.warning("jaxpt program cache: removed %s (it failed to run)", path)
            return True
    return False


_HIT = "/jax/compilation_cache/cache_hits"
_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"  # XLA compiled (or JAX's cache
# answered): JAX's in-memory copy of an executable comes back without it


@contextlib.contextmanager
def _compiled_afresh():
    """Around a compile: yields a function that tells whether the executable was compiled,
    not loaded from JAX's persistent cache, nor JAX's in-memory copy of one it loaded earlier
    in the process. Only such an executable is stored: on the CPU (jaxlib 0.10), an executable
    that JAX deserialized from its cache serializes without its kernels ("Function ... not
    found" when the copy runs). So JAX's cache is bypassed for this compile, where this JAX
    allows it, its hits are watched, where it reports them, and so are its compiles."""
    import jax

    bypassed = False
    saved = None
    try:
        from jax._src import compilation_cache as cc  # private; without it, hits are watched

        saved = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        cc.reset_cache()  # JAX decides once whether its cache is used; decide again
        bypassed = True
    except Exception:  # noqa: BLE001
        if saved is not None:
            jax.config.update("jax_enable_compilation_cache", saved)
    hits, compiles = [], []

    def listener(event, *a, **kw):
        if event == _HIT:
            hits.append(event)

    def durations(event, *a, **kw):
        if event == _BACKEND_COMPILE:
            compiles.append(event)

    watching = timing = False
    try:
        import jax.monitoring

        if hasattr(jax.monitoring, "unregister_event_listener"):
            jax.monitoring.register_event_listener(listener)
            watching = True
        if hasattr(jax.monitoring, "unregister_event_duration_listener"):
            jax.monitoring.register_event_duration_secs_listener(durations)
            timing = True
    except (ImportError, AttributeError):
        pass
    try:
        # An executable JAX keeps in memory comes back with neither event. Where JAX's own cache
        # is on, it may be one JAX loaded from there earlier: then (where compile events are
        # reported) only this compile's own executable is stored.
        jax_cache = bool(getattr(jax.config, "jax_compilation_cache_dir", None)) and saved is not False
        yield lambda: (bypassed or watching) and not hits and (compiles or not timing or not jax_cache)
    finally:
        if watching:
            with contextlib.suppress(Exception):
                jax.monitoring.unregister_event_listener(listener)
        if timing:
            with contextlib.suppress(Exception):
                jax.monitoring.unregister_event_duration_listener(durations)
        if bypassed:
            jax.config.update("jax_enable_compilation_cache", saved)
            cc.reset_cache()


# Programs this process loaded or stored, by (directory, key), with their entry's path: the
# next frame of a scene (the same program) does not load it again. The oldest go first
# beyond _KEEP.
_LOADED: dict = {}
_KEEP = 8


def _remember(k, compiled, path: Path) -> None:
    _LOADED.pop(k, None)
    _LOADED[k] = (compiled, path)
    while len(_LOADED) > _KEEP:
        _LOADED.pop(next(iter(_LOADED)))
