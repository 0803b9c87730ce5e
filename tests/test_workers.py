"""CPU worker processes (jaxpt.parallel.workers): the single-device estimator, its sub-passes split over
processes pinned to their own cores, the sums added once at the end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.io.image import read_image
from jaxpt.render import RenderSession, render
from jaxpt.io.scene_file import parse_scene
from jaxpt.parallel.workers import WorkerPool, WorkerSession, _cpu_sets, render_workers

ROOT = Path(__file__).resolve().parents[1]


def _scene():
    return build_scene(parse_scene(box_scene(res=(16, 12), spp=4, extra_materials="""
MATERIAL 2
RGB 0.9 0.9 0.9
REFL 1
""", extra_objects="""
OBJECT 7
sphere
material 2
frame 0
TRANS 1 3 0
ROTAT 0 0 0
SCALE 3 3 3
""")))


def test_stopping_keeps_the_samples_done():
    """A progress callback that asks to stop at its first call: the workers stop early (a worker
    that compiled first may have run many passes while the other compiled, and passes run on
    while the parent reads their reports: those count), each after a whole pass, and the image
    is the estimate of the samples done."""
    sc = _scene()
    seen = []

    def progress(spp_now):
        seen.append(spp_now)
        return True

    r = render_workers(sc, spp=4000, workers=2, key=7, spp_per_pass=2, progress=progress)
    assert r.stopped and len(seen) == 1
    assert r.spp_done == sum(r.worker_spp) and seen[0] <= r.spp_done < 4000
    assert all(n % 2 == 0 for n in r.worker_spp)
    assert np.all(np.isfinite(r.image)) and r.image.mean() > 0
    assert r.segments > 0 and r.nonfinite_samples == 0 and r.image.dtype == np.float32
    assert r.compile_seconds > 0 and 0 < r.render_seconds <= r.seconds


def test_a_worker_that_dies_fails_the_render_and_ends_the_others():
    """A worker killed mid-render (as the OOM killer would): iterating the passes raises with
    its exit status, and no worker is left running. (A worker renders from its compile on, so
    while the other still compiles it may finish a short render: the render is long enough
    that the kill always finds it rendering.)"""
    from jaxpt.parallel.workers import WorkerSession

    s = WorkerSession(_scene(), spp=2_000_000, workers=2, key=1, spp_per_pass=2)
    s.compile()
    assert s._procs[1].is_alive() and 1 not in s._totals
    s._procs[1].kill()
    with pytest.raises(RuntimeError, match="render worker 1 exited with status -9"):
        for _ in s.passes():
            pass
    assert not any(p.is_alive() for p in s._procs)


def test_snapshot_is_the_image_of_the_sub_passes_done():
    """``snapshot()`` between passes: every worker's sum after its current pass. Its image is
    that of exactly the sub-passes the workers had done by then (a prefix of each worker's
    share of the plan), to the order of the additions; the workers go on after it, and the image
    after stopping holds the samples of both snapshots and more."""
    from jaxpt.parallel.workers import WorkerSession

    sc = _scene()
    spp = 4000
    s = WorkerSession(sc, spp=spp, workers=2, key=5, spp_per_pass=2)
    snaps = []
    for i, _ in enumerate(s.passes()):
        if i in (0, 3):
            snaps.append(s.snapshot())
        if i == 5:
            break
    final = s.image()
    assert len(snaps) == 2 and s.stopped

    def image_of(worker_spp):
        ref = RenderSession(sc, spp=spp, key=5, spp_per_pass=2)
        for w, n in enumerate(worker_spp):
            done = 0
            for q, kv in s._plan[w]:
                if done >= n:
                    break
                if kv:
                    ref.run_sub_pass(q, kv)
                    done += kv
            assert done == n
        return ref.image()

    for snap in snaps:
        assert 2 <= sum(snap.worker_spp) < spp and all(n % 2 == 0 for n in snap.worker_spp)
        np.testing.assert_allclose(snap.image, image_of(snap.worker_spp), rtol=2e-6, atol=1e-7)
    assert all(a <= b for a, b in zip(snaps[0].worker_spp, snaps[1].worker_spp, strict=True))
    assert all(a <= b for a, b in zip(snaps[1].worker_spp, s.device_spp, strict=True))
    np.testing.assert_allclose(final, image_of(s.device_spp), rtol=2e-6, atol=1e-7)


def test_bad_arguments_fail_before_any_worker_starts():
    sc = _scene()
    with pytest.raises(ValueError, match="workers must be >= 1"):
        render_workers(sc, spp=4, workers=0)
    with pytest.raises(ValueError, match="devices= is not allowed"):
        render_workers(sc, spp=4, workers=2, devices="all")
    with pytest.raises(ValueError, match="unknown variant"):
        render_workers(sc, spp=4, workers=2, variant="nope")


def test_cores_are_dealt_out_without_overlap():
    sets = _cpu_sets(2)
    assert len(sets) == 2 and all(sets)
    flat = [c for s in sets for c in s]
    if len(flat) == len(set(flat)):  # at least two cores: disjoint shares covering them all
        assert sorted(flat) == sorted(set(flat))


def _cli(*args, cwd):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.run([sys.executable, "-m", "jaxpt", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_cli_workers_render_and_report(tmp_path):
    """``jaxpt render --workers 2``: worker 0 traces sub-passes 0 and 2, worker 1 sub-passes 1
    and 3 of the single-device render with the same spp per pass: the same samples, so the same
    path segments and the same image up to the order of the additions (float32: a few ulp).
    The report names the workers and each one's samples. With ``--write-every`` (images so far
    written from the workers' snapshots on the way)."""
    text = box_scene(res=(12, 8), spp=7, depth=4)
    (tmp_path / "box.txt").write_text(text)
    p = _cli("box.txt", "--workers", "2", "--spp-per-pass", "2", "--json", "--out", "w.exr", "--seed", "3",
             "--write-every", "1e-9", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout[p.stdout.index("{\n"):])
    assert (rep["workers"], rep["devices"], rep["spp"], rep["spp_per_device"]) == (2, 2, 7, [4, 3])
    assert rep["interrupted"] is False and rep["nonfinite_samples"] == 0
    assert rep["checkpoints"] >= 1  # --write-every: snapshots on the way leave the image as it is
    s = RenderSession(build_scene(parse_scene(text)), spp=7, key=3, spp_per_pass=2, depth=4)
    for _ in s.passes():
        pass
    assert rep["segments"] == s.segments
    np.testing.assert_allclose(read_image(tmp_path / "w.exr"), s.image(), rtol=2e-6, atol=1e-7)


def test_cli_workers_refuses_devices(tmp_path, monkeypatch, capsys):
    from jaxpt.cli.main import main

    (tmp_path / "box.txt").write_text(box_scene(res=(4, 4), spp=1))
    monkeypatch.chdir(tmp_path)
    assert main(["box.txt", "--workers", "2", "--out", "bad.exr", "--devices", "2"]) == 2
    assert "--workers runs its own processes" in capsys.readouterr().err
    assert not (tmp_path / "bad.exr").exists()


def _anim_text():
    """A scene with a moving sphere: two frames of the same structure, other arrays."""
    from test_cli import box_scene as cli_box_scene

    return cli_box_scene("anim.exr", res="12 8", spp=4, moving_sphere=True)


def _frames():
    desc = parse_scene(_anim_text())
    assert desc.num_frames == 2
    return [build_scene(desc, frame=f) for f in range(2)]


def test_a_pool_renders_frame_after_frame_on_the_same_workers():
    """Two frames on one WorkerPool: the same processes, the second frame's program found in
    their cache (compiles in well under a second, against the first's several), each frame's
    image that of the single-device render with the same spp per pass (2e-6 relative), a
    frame stopped early leaves the next one whole, and workers started in float32 refuse a
    float64 scene."""
    frames = _frames()
    with WorkerPool(2) as pool:
        stopped = WorkerSession(frames[0], spp=400, key=5, spp_per_pass=2, pool=pool)
        stopped.compile()
        pids = [p.pid for p in pool.procs]
        for _ in stopped.passes():
            break  # stop after the workers' current passes
        assert stopped.stopped and 0 < stopped.spp_done < 400
        assert all(p.is_alive() for p in pool.procs)
        for f, scene in enumerate(frames):
            s = WorkerSession(scene, spp=4, key=5, spp_per_pass=1, pool=pool)
            s.compile()
            assert [p.pid for p in pool.procs] == pids
            for _ in s.passes():
                pass
            assert s.spp_done == 4 and s.device_spp == [2, 2] and not s.stopped
            ref = RenderSession(scene, spp=4, key=5, spp_per_pass=1)
            for _ in ref.passes():
                pass
            np.testing.assert_allclose(s.image(), ref.image(), rtol=2e-6, atol=1e-7)
            assert s.segments == ref.segments
            if f == 1:
                assert s.compile_seconds < 0.5 < stopped.compile_seconds, (s.compile_seconds,
                                                                           stopped.compile_seconds)
        s.close()  # a shared pool's workers stay when a session that is done closes
        assert all(p.is_alive() for p in pool.procs)
        import jax  # workers started in float32 refuse a float64 scene (their JAX has one mode)

        with jax.enable_x64(True):
            f64 = build_scene(parse_scene(_anim_text()), dtype=np.float64)
            assert f64.camera.eye.dtype == np.float64
            with pytest.raises(ValueError, match="float32 or float64 scenes, not both"):
                WorkerSession(f64, spp=4, pool=pool)
        assert all(p.is_alive() for p in pool.procs) and [p.pid for p in pool.procs] == pids
    assert not any(p.is_alive() for p in pool.procs)
    with pytest.raises(RuntimeError, match="closed"):
        WorkerSession(frames[0], spp=4, pool=pool)
    with pytest.raises(ValueError, match="the pool has 2"):
        WorkerSession(frames[0], spp=4, workers=3, pool=WorkerPool(2))


def test_cli_workers_render_every_frame_on_one_pool(tmp_path):
    """``jaxpt render --workers 2 --all-frames``: both frames on the same two workers (the
    second compiles nothing), each the single-device render's image."""
    (tmp_path / "anim.txt").write_text(_anim_text())
    p = _cli("anim.txt", "--workers", "2", "--all-frames", "--spp-per-pass", "1", "--seed", "5", "--json",
             cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout[p.stdout.index("{\n"):])
    assert rep["workers"] == 2 and rep["frame"] == [0, 1] and rep["output"] == ["anim.0.exr", "anim.1.exr"]
    first, second = (r["compile_seconds"] for r in rep["per_frame"])
    assert second < 0.5 < first, (first, second)
    assert [r["spp_per_device"] for r in rep["per_frame"]] == [[2, 2], [2, 2]]
    for f, scene in enumerate(_frames()):
        ref = render(scene, spp=4, key=5, spp_per_pass=1)
        np.testing.assert_allclose(read_image(tmp_path / f"anim.{f}.exr"), ref, rtol=2e-6, atol=1e-7)
