"""The program cache (jaxpt.integrator.program_cache): compiled executables stored under a key
of everything that determines the program, loaded without tracing; entries that are corrupt,
stale or under another key ignored; programs with host callbacks never stored."""

from __future__ import annotations

import logging
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene

from jaxpt.build import build_scene
from jaxpt.integrator import program_cache as pc
from jaxpt.io.scene_file import parse_scene
from jaxpt.render import RenderSession


@partial(jax.jit, static_argnames=("scale",), donate_argnums=(1,))
def _step(x, total, scale):
    return total + scale * jnp.sin(x), jnp.sum(x)


def _args(n=64):
    return (jnp.linspace(0.0, 1.0, n, dtype=jnp.float32), jnp.ones((n,), jnp.float32))


@pytest.fixture
def cache(tmp_path, jax_cache_defaults):
    # (JAX's own persistent cache off, as in a process that has not turned it on: the test
    # run's shared one would make the program cache refuse JAX's in-memory copies of programs
    # these tests compiled before, which it stores when JAX's cache is off.)
    pc._LOADED.clear()
    with pc.active(tmp_path):
        yield tmp_path
    pc._LOADED.clear()


def _compile(args, scale=2.0):
    return pc.compile_program(_step, "step", args, {"scale": scale}, None, [jax.devices()[0]])


def test_off_by_default():
    assert pc.directory() is None
    _, loaded = _compile(_args())
    assert loaded is None


def test_hit_loads_without_tracing_and_gives_the_same_bits(cache, monkeypatch):
    args = _args()
    compiled, loaded = _compile(args)
    assert loaded is False
    (entry,) = cache.glob("step-*.bin")
    ref = [np.asarray(v) for v in compiled(*_args())]
    pc._LOADED.clear()  # as in a fresh process
    monkeypatch.setattr(_step, "lower", None)  # a hit must not trace or lower
    again, loaded = _compile(_args())
    assert loaded is True
    args = _args()
    out = again(*args)
    assert args[1].is_deleted()  # the donation holds
    for a, b in zip(ref, out, strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert _compile(_args())[0] is again  # the process keeps what it loaded


def test_key_covers_the_static_inputs():
    args = _args()
    k = pc.key("step", (("scale", 2.0),), args, None)
    assert k == pc.key("step", (("scale", 2.0),), _args(), None)
    assert k != pc.key("step", (("scale", 3.0),), args, None)
    assert k != pc.key("other", (("scale", 2.0),), args, None)
    assert k != pc.key("step", (("scale", 2.0),), _args(65), None)
    assert k != pc.key("step", (("scale", 2.0),), (args[0], args[1].astype(jnp.bfloat16)), None)
    assert k != pc.key("step", (("scale", 2.0),), (args[0], {"t": args[1]}), None)
    assert k != pc.key("step", (("scale", 2.0),), args, {"xla_cpu_prefer_vector_width": 256})
    assert k != pc.key("step", (("scale", 2.0),), (args[0], 1.0), None)  # weak-typed scalar


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty", "other_key"])
def test_bad_entry_falls_back_to_a_compile(cache, caplog, damage):
    compiled, _ = _compile(_args())
    ref = [np.asarray(v) for v in compiled(*_args())]
    (entry,) = cache.glob("step-*.bin")
    data = entry.read_bytes()
    if damage == "flip":
        b = bytearray(data)
        b[-100] ^= 0x01
        data = bytes(b)
    elif damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "empty":
        data = b""
    else:  # a valid entry of another program, under this program's name
        _compile(_args(), scale=3.0)
        (other,) = set(cache.glob("step-*.bin")) - {entry}
        data = other.read_bytes()
    entry.write_bytes(data)
    pc._LOADED.clear()
    with caplog.at_level(logging.WARNING, logger=pc.__name__):
        again, loaded = _compile(_args())
    assert loaded is False and "ignoring" in caplog.text
    for a, b in zip(ref, again(*_args()), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))
    pc._LOADED.clear()
    assert _compile(_args())[1] is True  # the entry was rewritten


def test_host_callbacks_are_not_stored(cache):
    @jax.jit
    def f(x):
        return jax.pure_callback(lambda v: np.asarray(v) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    compiled, loaded = pc.compile_program(f, "callback", (jnp.ones(4),), {}, None, [jax.devices()[0]])
    assert loaded is False and not list(cache.glob("callback-*"))
    np.testing.assert_array_equal(np.asarray(compiled(jnp.ones(4))), 2 * np.ones(4))


def test_session_recovers_from_a_loaded_program_that_fails(cache, monkeypatch):
    """A RenderSession whose pass program comes from the cache and fails its first pass drops
    the entry, compiles the pass afresh and renders the same image as an uncached session."""
    scene = build_scene(parse_scene(box_scene(res=(4, 4), spp=2, depth=2)))
    with pc.active(None):
        ref = RenderSession(scene, spp=2)
        for _ in ref.passes():
            pass
        assert ref.program_loaded is None
    first = RenderSession(scene, spp=2)
    first.compile()
    assert first.program_loaded is False
    (entry,) = cache.glob("pass_step-*.bin")

    class Broken:
        def __call__(self, *args):
            raise RuntimeError("NOT_FOUND: Function fusion.1 not found")

    broken = Broken()
    pc._LOADED.clear()
    monkeypatch.setattr(pc, "load", lambda *a: broken)
    s = RenderSession(scene, spp=2)
    s.compile()
    assert s.program_loaded is True and s._compiled is broken
    for _ in s.passes():
        pass
    assert s.program_loaded is False and not entry.exists()
    np.testing.assert_array_equal(s.image(), ref.image())


def test_an_executable_from_jaxs_own_cache_is_not_stored(cache, tmp_path_factory):
    """A process that uses JAX's persistent cache itself and has loaded a program from it
    before: the same program compiled under the program cache is JAX's in-memory copy of the
    loaded one (which, on the CPU, serializes without its kernels). It must not be stored as
    if compiled; whatever is stored must run in a fresh process (here: after forgetting what
    this one loaded)."""
    from jax._src import compilation_cache as cc

    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes", "jax_enable_compilation_cache")
    saved = {n: getattr(jax.config, n) for n in names}
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax-cache")))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        jax.config.update("jax_enable_compilation_cache", True)
        cc.reset_cache()
        jax.clear_caches()
        _step.lower(*_args(48), scale=3.0).compile()  # compiled, written to JAX's cache
        jax.clear_caches()
        _step.lower(*_args(48), scale=3.0).compile()  # loaded from JAX's cache
        _compile(_args(48), scale=3.0)  # the same program, now under the program cache
    finally:
        for n, v in saved.items():
            jax.config.update(n, v)
        cc.reset_cache()
    pc._LOADED.clear()  # as in a fresh process
    compiled, _ = _compile(_args(48), scale=3.0)
    out = compiled(*_args(48))
    np.testing.assert_allclose(np.asarray(out[0]), 1.0 + 3.0 * np.sin(np.linspace(0.0, 1.0, 48)), rtol=1e-6)
