"""Shared test set-up: strict promotion (as Equinox does) and small scene builders."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# The suite compiles about 200 distinct pass programs, and compiling is most of its time. XLA's
# legacy CPU fusion emitters compile them in less time than the default (newer) ones (the seed
# scene's pass in 43% less, the mesh scene's in 15% less: docs/PERF.md), from the
# same optimized HLO; the images agree to float rounding (test_codegen.py checks
# that, and renders the default codegen against the reference). JAXPT_TEST_CODEGEN=default
# runs the whole suite with XLA's default instead. Set here, before JAX starts, so that the
# CLI's subprocesses inherit it.
FAST_CODEGEN_FLAG = "--xla_cpu_use_fusion_emitters=false"
if (os.environ.get("JAXPT_TEST_CODEGEN", "fast") == "fast"
        and "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", "")):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + FAST_CODEGEN_FLAG).strip()

# One compilation cache for the whole test run, in a temporary directory that is never the
# user's ($JAXPT_CACHE_DIR, default ~/.cache/jaxpt/xla): JAX's persistent cache for the tests'
# own compiles (below), and the CLI's cache for its subprocesses, which inherit $JAXPT_CACHE_DIR,
# so that a program compiled once in the run (by either pytest-xdist worker) is loaded after
# (tracing and lowering still run). The controlling process (pytest itself, or pytest-xdist's
# controller, whose environment its workers inherit) makes the directory and removes it when
# it exits, after its workers; a worker started without one makes and removes its own. Tests
# of the caches set their own directories; `jax_cache_defaults` gives a test JAX's settings.
_SHARED_CACHE_ENV = "JAXPT_TEST_SESSION_CACHE"
if os.environ.get("PYTEST_XDIST_WORKER") and os.path.isdir(os.environ.get(_SHARED_CACHE_ENV, "")):
    TEST_CACHE_DIR = os.environ[_SHARED_CACHE_ENV]
else:
    TEST_CACHE_DIR = tempfile.mkdtemp(prefix="jaxpt-test-cache-")
    os.environ[_SHARED_CACHE_ENV] = TEST_CACHE_DIR
    atexit.register(shutil.rmtree, TEST_CACHE_DIR, ignore_errors=True)
os.environ["JAXPT_CACHE_DIR"] = TEST_CACHE_DIR

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

# JAX's persistent cache for this process's compiles: programs that take half a second or more
# to compile (the pass programs; the suite's ~1600 small programs of single operations would
# cost about as much to write as their hits save). Beside test files sharing programs, it
# serves one test compiling the same program twice by two routes, which JAX's in-memory caches
# (keyed by the traced function, not by the program) miss: jax.grad after jax.jacfwd of a
# render compiles the forward columns again, the same program. (Where JAX's cache is on, jaxpt's
# program cache stores only what XLA compiled in that very call, never JAX's in-memory copy of
# a program compiled or loaded before: a test that expects it to store a program it compiled
# earlier runs with `jax_cache_defaults`, as tests/test_program_cache.py does.)
TEST_CACHE_CONFIG = {"jax_compilation_cache_dir": TEST_CACHE_DIR,
                     "jax_persistent_cache_min_compile_time_secs": 0.5,
                     "jax_persistent_cache_min_entry_size_bytes": -1}
for _name, _value in TEST_CACHE_CONFIG.items():
    jax.config.update(_name, _value)


@pytest.fixture
def jax_cache_defaults():
    """JAX's own cache settings (no persistent cache) for the test, the test run's after it."""
    from jax._src import compilation_cache

    defaults = {"jax_compilation_cache_dir": None, "jax_persistent_cache_min_compile_time_secs": 1.0,
                "jax_persistent_cache_min_entry_size_bytes": 0}
    saved = {name: getattr(jax.config, name) for name in defaults}
    for name, value in defaults.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()  # JAX decides once whether its cache is used; decide again
    try:
        yield
    finally:
        for name, value in saved.items():
            jax.config.update(name, value)
        compilation_cache.reset_cache()


def box_scene(*, res=(16, 16), spp=4, depth=8, extra_materials="", extra_objects="",
              wall_rgb="0.5 0.5 0.5", wall_emit=0.0, light=True, camera_extra="", eye="0 5 9.5"):
    """A closed six-wall box (walls are thin cubes) with optional ceiling light.

    Materials: 0 walls, 1 light; extra materials are numbered from 2. Objects: 6 walls,
    then the light (if any), then extra objects (numbered by the caller from 6 or 7)."""
    if camera_extra and not camera_extra.endswith("\n"):
        camera_extra += "\n"
    mats = f"""
MATERIAL 0
RGB {wall_rgb}
EMITTANCE {wall_emit}

MATERIAL 1
RGB 1 1 1
EMITTANCE 15
""" + extra_materials
    cam = f"""
CAMERA
RES {res[0]} {res[1]}
FOVY 30
ITERATIONS {spp}
FILE out.exr
DEPTH {depth}
{camera_extra}frame 0
EYE {eye}
VIEW 0 0 -1
UP 0 1 0
"""
    # Closed: side walls, floor and ceiling run from the back wall (z=-5) to the front (z=10).
    walls = [("0 0 2.5", "10.2 0.1 15.2"), ("0 10 2.5", "10.2 0.1 15.2"), ("-5 5 2.5", "0.1 10.2 15.2"),
             ("5 5 2.5", "0.1 10.2 15.2"), ("0 5 -5", "10.2 10.2 0.1"), ("0 5 10", "10.2 10.2 0.1")]
    objs = ""
    for i, (t, s) in enumerate(walls):
        objs += f"\nOBJECT {i}\ncube\nmaterial 0\nframe 0\nTRANS {t}\nROTAT 0 0 0\nSCALE {s}\n"
    if light:
        objs += "\nOBJECT 6\ncube\nmaterial 1\nframe 0\nTRANS 0 9.7 0\nROTAT 0 0 0\nSCALE 3 0.3 3\n"
    return mats + cam + objs + extra_objects


def scene_object(i: int, kind: str, material: int, trans: str, scale: str, rotat: str = "0 0 0") -> str:
    """One OBJECT block of the scene format (frame 0)."""
    return (f"\nOBJECT {i}\n{kind}\nmaterial {material}\nframe 0\nTRANS {trans}\nROTAT {rotat}\n"
            f"SCALE {scale}\n")


@pytest.fixture
def seed_scene_path():
    from pathlib import Path

    return Path(__file__).resolve().parents[1] / "scenes" / "cornell.txt"


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module: the suite compiles hundreds of
    distinct programs (every scene structure is its own), and holding them all grows the
    process by gigabytes."""
    yield
    jax.clear_caches()


# The test files in decreasing order of their time on the 2-core machine (most of it compiling),
# so that pytest-xdist's per-file scheduling (--dist loadfile) hands out the long files first and
# the two workers finish together instead of one idling while the other runs a long file last.
# Only the order of files changes; the tests inside a file keep theirs.
LONGEST_FIRST = ("test_render", "test_param_grad", "test_stability", "test_param_grad_lens_media",
                 "test_mesh_render", "test_workers", "test_replay", "test_media", "test_cli",
                 "test_distributed", "test_fusion", "test_grad", "test_embree", "test_first_use",
                 "test_converge", "test_bvh", "test_bench", "test_codegen", "test_pallas_bvh")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))
