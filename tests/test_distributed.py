"""Rendering on several devices (jaxpt.parallel.distributed), on CPU: a child process with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` renders tiny scenes on 1 and 4 devices
and hands the images back; the checks run here. See docs/DISTRIBUTED.md for what is
bit-identical."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import jaxpt
from jaxpt.parallel import distributed as dist
from jaxpt import read_image
from jaxpt.metrics import block_means

ROOT = Path(jaxpt.__file__).resolve().parent.parent

_CHILD = r"""
import json, sys
import numpy as np
import jax
sys.path.insert(0, sys.argv[2])
from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.io.scene_file import parse_scene
from jaxpt.render import RenderSession, render
from jaxpt.parallel import distributed as dist
from jaxpt.parallel.reference import partitioned_reference

assert len(jax.devices()) == 4, jax.devices()
out = {}
sc = build_scene(parse_scene(box_scene(res=(12, 10), spp=13)))

def run(**kw):
    s = RenderSession(sc, key=3, **kw)
    seen = [p.spp_done for p in s.passes()]
    return s, seen

# Same partition (k = 2 samples per cell per pass), spp 13 = 7 sub-passes: an uneven split.
plain, plain_seen = run(spp=13, spp_per_pass=2)
one, _ = run(spp=13, spp_per_pass=2, devices=1)
ps, ps_seen = run(spp=13, spp_per_pass=2, devices=4)
od, _ = run(spp=13, spp_per_pass=2, devices=4, reduction="ordered")
ref, ref_nf, ref_seg = partitioned_reference(sc, spp=13, n_devices=4, spp_per_pass=2, key=3)
# Default k with 4 devices and spp 5 (not divisible by 4).
uneven, uneven_seen = run(spp=5, devices=4)
uneven_plain, _ = run(spp=5, spp_per_pass=uneven.cfg.spp_per_pass)
# Zero-variance furnace (no NEE, depth 1): any miscount of samples shows in the image.
fur_desc = parse_scene(box_scene(res=(12, 12), spp=8, depth=1, wall_rgb="0.5 0.5 0.5", wall_emit=1.0,
                                 light=False, eye="0 5 8"))
fur = build_scene(fur_desc)
f4 = RenderSession(fur, spp=7, key=1, nee=False, spp_per_pass=1, devices="all")
for _ in f4.passes():
    pass
# Progressive on 4 devices: the spp raised between passes (the plan is made anew), by hand and
# through jaxpt.converge; same configuration as f4, so nothing more to compile.
from jaxpt.converge import convergence
prog = RenderSession(fur, spp=1, key=1, nee=False, spp_per_pass=1, devices="all")
prog_pts = []
for p in (1, 2, 3, 5, 7):
    prog.spp = p
    for _ in prog.passes():
        pass
    prog_pts.append(dict(spp_done=prog.spp_done, device_spp=prog.device_spp,
                         err=float(np.abs(prog.image() - 0.5).max())))
conv = convergence(fur_desc, spp_points=[1, 2, 3, 5, 7], reference=np.full((12, 12, 3), 0.5),
                   nee=False, spp_per_pass=1, devices="all", key=1)
out["progressive"] = dict(points=prog_pts, conv_devices=conv["devices"],
                          conv=[(q["spp"], q["relmse"]) for q in conv["points"]])
# Statistics: 4 devices (seed 1) against 1 device (seed 2), and a biased 4-device render; with
# the partition of ps and plain (2 spp per cell per pass), whose programs are compiled already.
stat_a = [render(sc, spp=16, key=key, devices=4, spp_per_pass=2) for key in (1, 3)]
stat_b = [render(sc, spp=16, key=key, spp_per_pass=2) for key in (2, 4)]
stat_bad = [render(sc, spp=16, key=key, devices=4, depth=1, spp_per_pass=2) for key in (1, 3)]
# A second multi-device render of the same configuration compiles nothing.
import jax.monitoring
compiles = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: compiles.append(name) if name.endswith("backend_compile_duration") else None)
again = render(sc, spp=16, key=1, devices=4, spp_per_pass=2)
out["cache"] = dict(recompiles=len(compiles), again_equal=bool(np.array_equal(again, stat_a[0])))

for name, s in (("plain", plain), ("one", one), ("psum", ps), ("ordered", od), ("uneven", uneven),
                ("uneven_plain", uneven_plain), ("furnace", f4)):
    out[name] = dict(image=s.image().tolist(), spp_done=s.spp_done, device_spp=s.device_spp,
                     segments=s.segments, nonfinite=s.nonfinite_samples, k=s.cfg.spp_per_pass,
                     devices=s.n_devices)
out["seen"] = dict(plain=plain_seen, psum=ps_seen, uneven=uneven_seen)
out["ref"] = dict(image=ref.tolist(), segments=ref_seg, nonfinite=ref_nf)
out["stat"] = dict(a=np.array(stat_a).tolist(), b=np.array(stat_b).tolist(),
                   bad=np.array(stat_bad).tolist())
print("RESULT" + json.dumps(out))
"""


def _env(n_devices: int = 4) -> dict:
    env = dict(os.environ)
    flag = f"--xla_force_host_platform_device_count={n_devices}"
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("JAX_COORDINATOR_ADDRESS", None)
    return env


@pytest.fixture(scope="module")
def child():
    p = subprocess.run([sys.executable, "-c", _CHILD, "x", str(ROOT / "tests")], env=_env(), cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-4000:]
    line = next(x for x in p.stdout.splitlines() if x.startswith("RESULT"))
    out = json.loads(line[len("RESULT"):])
    for v in out.values():
        for key in ("image", "a", "b", "bad"):
            if key in v:
                v[key] = np.asarray(v[key], np.float32)
    return out


def test_plan_covers_every_sample_once():
    """The partition hands out sample indices 0..spp-1 of every cell exactly once, for even and
    uneven splits, and device d gets sub-passes d, d+D, d+2D, ..."""
    for spp in (1, 5, 7, 13, 64, 100):
        for k in (1, 2, 3, 8):
            for n in (1, 2, 3, 4, 8):
                got = []
                for g, entries in enumerate(dist.plan(spp, k, n)):
                    assert len(entries) == n
                    for d, (q, kv) in enumerate(entries):
                        assert q == g * n + d and 0 <= kv <= k
                        got += range(q * k, q * k + kv)
                assert got == list(range(spp)), (spp, k, n)
                # no global pass is wholly idle
                assert all(any(kv for _, kv in e) for e in dist.plan(spp, k, n))


def test_balanced_spp_per_pass():
    """The default k for D devices leaves no device idle when D*k can divide spp (the 800x800,
    4096-spp benchmark: k=8 on 1..8 devices), and stays within [k0/2, 2 k0]."""
    for n in (1, 2, 4, 8):
        k = dist.balanced_spp_per_pass(800 * 800, 4096, n)
        assert 4096 % (k * n) == 0, (n, k)
    assert dist.balanced_spp_per_pass(100, 5, 4) <= 2  # at most ceil(5/4) samples per device


def test_four_devices_ordered_is_bit_identical_to_one(child):
    """reduction='ordered': the 4-device image is the single-device render with the same
    spp_per_pass, bit for bit; devices=1 is devices=None bit for bit."""
    assert child["psum"]["devices"] == 4 and child["plain"]["devices"] == 1
    assert np.array_equal(child["ordered"]["image"], child["plain"]["image"])
    assert np.array_equal(child["one"]["image"], child["plain"]["image"])


def test_four_devices_psum(child):
    """reduction='psum': bit-identical to the partitioned single-device reference (XLA's CPU
    all-reduce sums in device order), and equal to the plain render up to float re-association."""
    assert np.array_equal(child["psum"]["image"], child["ref"]["image"])
    np.testing.assert_allclose(child["psum"]["image"], child["plain"]["image"], rtol=1e-5, atol=1e-6)


def test_sample_counts_add_up(child):
    """spp 13 in passes of 2 per device on 4 devices: sub-passes of 2,2,2,2 | 2,2,1,- samples;
    the per-device counts add up to spp, and the devices trace exactly the single-device
    paths (same segment and dropped-sample totals)."""
    ps, plain = child["psum"], child["plain"]
    assert ps["spp_done"] == plain["spp_done"] == 13
    assert ps["device_spp"] == [4, 4, 3, 2] and sum(ps["device_spp"]) == 13
    assert child["seen"]["psum"] == [8, 13] and child["seen"]["plain"] == [2, 4, 6, 8, 10, 12, 13]
    for name in ("psum", "ordered", "one"):
        assert child[name]["segments"] == plain["segments"] == child["ref"]["segments"]
        assert child[name]["nonfinite"] == plain["nonfinite"]
    f = child["furnace"]
    assert f["devices"] == 4 and f["device_spp"] == [2, 2, 2, 1]
    np.testing.assert_allclose(f["image"], 0.5, rtol=1e-6)  # zero variance: exact only if counted right


def test_progressive_spp_on_four_devices(child):
    """Raising a 4-device session's spp between passes (what jaxpt converge does at each of its
    points) stops exactly at each point, and every sample is counted: the zero-variance
    furnace is exact at every point, by hand and through convergence(devices="all")."""
    pr = child["progressive"]
    assert [q["spp_done"] for q in pr["points"]] == [1, 2, 3, 5, 7]
    assert all(sum(q["device_spp"]) == q["spp_done"] for q in pr["points"])
    assert pr["points"][-1]["device_spp"] != [7, 0, 0, 0]  # the later passes are split
    assert max(q["err"] for q in pr["points"]) < 1e-6
    assert pr["conv_devices"] == 4
    assert [s for s, _ in pr["conv"]] == [1, 2, 3, 5, 7] and max(e for _, e in pr["conv"]) < 1e-10


def test_replanned_passes_take_fresh_sample_indices():
    """plan(start=...) continues a progressive session: the sub-pass indices of the new plan
    follow the ones already run, so no sample index of a cell is used twice, and the new
    passes hand out exactly the samples asked for."""
    for k in (1, 2, 3, 8):
        for n in (1, 2, 4):
            done_q, spp_done, passes = set(), 0, []
            for target in (1, 2, 5, 8, 13, 40):
                new = dist.plan(target - spp_done, k, n, start=len(passes))
                passes += new
                for entries in new:
                    for q, kv in entries:
                        assert q not in done_q
                        done_q.add(q)
                        spp_done += kv
                assert spp_done == target, (k, n, target)
            assert [q for e in passes for q, _ in e] == list(range(len(passes) * n))


def _eager_plan(spp, k, n, start=0):
    """The plan as every pass's entries in one list (what plan() built before it was lazy)."""
    return [[(start * n + g * n + d, dist.sub_pass_valid(spp, k, g * n + d)) for d in range(n)]
            for g in range(dist.num_global_passes(spp, k, n))]


def test_plan_is_lazy_and_equals_the_eager_plan():
    """plan() computes pass g's entries from g: len, indexing (negative too), iteration, slices
    and a replanned chain (prefix + plan(start=...)) equal the eager list on small cases, and a
    plan of 5e9 samples on 2 devices (9.8 million passes; 32 s and 2.9 GiB eager) is made and
    indexed at once."""
    import time

    for spp in (0, 1, 5, 7, 13, 64, 100):
        for k in (1, 2, 3, 8):
            for n in (1, 2, 3, 4):
                for start in (0, 3):
                    p, e = dist.plan(spp, k, n, start), _eager_plan(spp, k, n, start)
                    assert len(p) == len(e) and list(p) == e and p == e
                    assert [p[g] for g in range(len(p))] == e
                    if e:
                        assert p[-1] == e[-1]
                    for cut in range(len(e) + 1):
                        chained = p[:cut] + dist.plan(5, k, n, start + cut)
                        assert list(chained) == e[:cut] + _eager_plan(5, k, n, start + cut)
    with pytest.raises(IndexError):
        dist.plan(5, 2, 2)[2]
    t0 = time.perf_counter()
    huge = dist.plan(5_000_000_000, 256, 2)
    assert len(huge) == 9_765_625
    assert huge[0] == [(0, 256), (1, 256)] and huge[len(huge) - 1] == [(19531248, 256), (19531249, 256)]
    state = dist.ShardedState(devices=[0, 1], mesh=None, reduction="psum", step_fn=None, scene=None,
                              seed=None, plan=huge, device_spp=[0, 0])
    state.replan(7, 1000, 256)  # raise/lower spp after 7 passes, as RenderSession.spp does
    assert len(state.plan) == 9 and state.plan[7] == [(14, 256), (15, 256)]
    assert state.plan[8] == [(16, 256), (17, 232)]
    assert time.perf_counter() - t0 < 0.1


def test_second_render_compiles_nothing(child):
    """The sharded pass is cached per (config, mesh, reduction): rendering the same
    configuration again with devices=4 runs the compiled program (before: 3 s of compile
    each time), and gives the same image."""
    assert child["cache"] == dict(recompiles=0, again_equal=True)


def test_uneven_split_default_k(child):
    u = child["uneven"]
    assert u["spp_done"] == 5 and sum(u["device_spp"]) == 5 and max(u["device_spp"]) <= 2
    assert child["seen"]["uneven"][-1] == 5
    assert u["segments"] == child["uneven_plain"]["segments"]
    np.testing.assert_allclose(u["image"], child["uneven_plain"]["image"], rtol=1e-5, atol=1e-6)


def _two_seed_stat(a, b, blk=2):
    """a, b: two renders each (independent seeds). Squared block differences of the two-seed
    means (channel 0; the test scene is grey) over the two-seed noise estimate: about F(n, n)
    when a and b share expectations (as in tests/test_render.py)."""
    a, b = a[..., :1], b[..., :1]
    d = block_means((a[0] + a[1]) / 2 - (b[0] + b[1]) / 2, blk)
    noise = (block_means(a[0] - a[1], blk) ** 2 + block_means(b[0] - b[1], blk) ** 2) / 4
    return float(np.sum(d**2) / np.sum(noise)), d.size


def test_four_devices_match_one_statistically(child):
    """Independent seeds, 4 devices against 1, 2x2-pixel blocks: the statistic stays below the
    99.9% quantile of F(n, n); truncating the 4-device paths at depth 1 exceeds it."""
    st = child["stat"]
    t, n = _two_seed_stat(st["a"], st["b"])
    limit = stats.f.ppf(0.999, n, n)
    assert n >= 30 and t < limit, (t, limit, n)
    t_bad, _ = _two_seed_stat(st["bad"], st["b"])
    assert t_bad > limit, (t_bad, limit)


def _cli(*args, cwd, env):
    return subprocess.run([sys.executable, "-m", "jaxpt", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def _scene_file(tmp_path: Path) -> Path:
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import box_scene

    p = tmp_path / "box.txt"
    p.write_text(box_scene(res=(8, 8), spp=5, depth=3))
    return p


def test_cli_devices(tmp_path):
    """``--devices 4 --reduction ordered`` writes the single-device image bit for bit, and
    --json reports the devices; a count above the devices available is a usage error."""
    scene = _scene_file(tmp_path)
    env = _env()
    one = _cli(str(scene), "--spp-per-pass", "1", "--out", "one.exr", "--json", cwd=tmp_path, env=env)
    assert one.returncode == 0, one.stderr
    four = _cli(str(scene), "--spp-per-pass", "1", "--out", "four.exr", "--json", "--devices", "4",
                "--reduction", "ordered", cwd=tmp_path, env=env)
    assert four.returncode == 0, four.stderr
    r1, r4 = json.loads(one.stdout), json.loads(four.stdout)
    assert r1["devices"] == 1 and r4["devices"] == 4 and r4["processes"] == 1
    assert r4["spp"] == 5 and r4["spp_per_device"] == [2, 1, 1, 1]
    assert r4["segments"] == r1["segments"]
    assert np.array_equal(read_image(tmp_path / "one.exr"), read_image(tmp_path / "four.exr"))
    bad = _cli(str(scene), "--devices", "5", cwd=tmp_path, env=env)
    assert bad.returncode == 2 and "4 device(s) available" in bad.stderr, bad.stderr
    assert not (tmp_path / "out.exr").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_two_processes(tmp_path):
    """Two processes of 2 CPU devices each (jax.distributed on localhost): process 0 writes
    the image, the same as one process with 4 devices (same partition, psum)."""
    scene = _scene_file(tmp_path)
    port = _free_port()
    env = _env(2)
    procs = [subprocess.Popen([sys.executable, "-m", "jaxpt", str(scene), "--spp-per-pass", "1", "--json",
                               "--out", "multi.exr", "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i)],
                              cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    if any(p.returncode for p in procs) and any("collective" in e.lower() or "gloo" in e.lower()
                                                 for _, e in outs):
        pytest.skip("this jax build has no cross-process CPU collectives: " + outs[0][1][-300:])
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
    text = outs[0][0]  # on CPU, Gloo may print "[Gloo] Rank ..." lines to stdout first
    rep = json.loads(text[text.index("{\n"):])
    assert rep["devices"] == 4 and rep["processes"] == 2 and rep["spp_per_device"] == [2, 1, 1, 1]
    assert "{" not in outs[1][0]  # process 1 prints no report
    single = _cli(str(scene), "--spp-per-pass", "1", "--out", "single.exr", "--devices", "4",
                  cwd=tmp_path, env=_env(4))
    assert single.returncode == 0, single.stderr
    np.testing.assert_allclose(read_image(tmp_path / "multi.exr"), read_image(tmp_path / "single.exr"),
                               rtol=1e-6, atol=1e-7)
