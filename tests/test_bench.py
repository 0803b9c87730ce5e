"""jaxpt bench: the state-traffic bound, the jaxpt/Mitsuba ratios, the JSON report, and the
translation of our scene format into a Mitsuba scene dict (plain Python: Mitsuba need not be
installed for these tests)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxpt.tools import bench, peer_mitsuba
from jaxpt.build import build_scene
from jaxpt.bundled import bundled_scene
from jaxpt.integrator.passes import pass_body
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import load_scene, parse_scene

SCENES = bundled_scene().parent


def _small(path, res=8):
    desc = load_scene(path)
    return dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, width=res, height=res))


def _while_eqns(jaxpr):
    for e in jaxpr.eqns:
        if e.primitive.name == "while":
            yield e
            continue
        for v in e.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _while_eqns(inner)


def _carried_lane_bytes(scene, pool, rng):
    """Bytes per lane of the while loop's carry, read from the traced program itself."""
    s = RenderSession(scene, spp=4, key=0, pool_size=pool, spp_per_pass=4, rng=rng)
    assert s.cfg.pool_size == pool
    jaxpr = jax.make_jaxpr(lambda *a: pass_body(*a, cfg=s.cfg))(*s._args(4))
    loops = list(_while_eqns(jaxpr.jaxpr))
    assert len(loops) == 1
    avals = [v.aval for v in loops[0].outvars]
    return sum(int(np.prod(a.shape[1:])) * a.dtype.itemsize for a in avals if a.shape and a.shape[0] == pool)


@pytest.mark.parametrize("rng", ["sobol", "hash"])
@pytest.mark.parametrize("name", ["cornell.txt", "medium.txt"])
def test_lane_bytes_is_what_the_loop_carries(name, rng):
    scene = build_scene(_small(SCENES / name))
    pool = 96  # differs from the pass buffer's length (k * cells = 256 at 8x8, 4 spp)
    assert bench.lane_bytes(scene, rng) == _carried_lane_bytes(scene, pool, rng)


def test_bandwidth_bound_arithmetic():
    run = {"segments_per_sample": 4.0, "segments_per_second": 1e9}
    b = bench.bandwidth_bound(run, 65, 2e12)
    assert b["bytes_per_segment"] == pytest.approx(2 * 65 + 3.0)
    assert b["state_bytes_per_second"] == pytest.approx(133e9)
    assert b["fraction_of_copy_bandwidth"] == pytest.approx(133e9 / 2e12)


def test_ratios_pick_the_fastest_nee_run_and_the_nee_time_to_error():
    out = {
        "runs": [
            {"scene": "a", "nee": True, "variant": "regen", "samples_per_second": 300.0},
            {"scene": "a", "nee": True, "variant": "mask", "samples_per_second": 100.0},
            {"scene": "a", "nee": False, "variant": "regen", "samples_per_second": 900.0},
        ],
        "time_to_error": [{"scene": "a", "nee": False, "seconds": 1.0},
                          {"scene": "a", "nee": True, "seconds": 6.0}],
        "mitsuba": {"runs": [{"scene": "a", "samples_per_second": 600.0,
                              "time_to_error": {"seconds": 2.0}},
                             {"scene": "b", "skipped": "media"}]},
    }
    (r,) = bench.ratios(out)
    assert r["variant"] == "regen"
    assert r["samples_per_second_ratio"] == pytest.approx(0.5)
    assert r["seconds_to_target_ratio"] == pytest.approx(3.0)


def test_bench_json_report(capsys):
    rc = bench.main(["--resolution", "16x16", "--spp", "2", "--variants", "regen", "--nee", "on",
                     "--mitsuba", "off", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    (r,) = out["runs"]
    assert r["spp"] == 2 and r["nee"] is True and r["samples_per_second"] > 0
    assert 3.0 <= r["segments_per_sample"] <= 8.0  # the seed scene at depth 8
    bw = r["bandwidth"]
    # the default (Sobol) sampler's carry: 69 bytes of path state + its 4-byte sample index
    # (checked against the traced loop by test_lane_bytes_is_what_the_loop_carries)
    assert r["rng"] == "sobol" and bw["lane_bytes"] == 73
    assert 0 < bw["fraction_of_copy_bandwidth"] < 1
    assert out["copy_bytes_per_second"] > 1e8
    assert "mitsuba" not in out


def test_bench_on_workers(capsys, monkeypatch):
    """``--workers 2``: the throughput run goes through two CPU worker processes, and the same
    samples give the same image as on the devices (to the additions' order). With
    ``--reference`` the error is read from the workers' snapshots while they go on: the target
    is reached, and the trace's samples and seconds grow from snapshot to snapshot (each
    snapshot holds every pass of the one before). One pool serves both runs."""
    ref = Path(__file__).resolve().parent / "data" / "sampleScene.ref.100x100.npy"
    args = ["--resolution", "20x20", "--spp", "4", "--variants", "regen", "--nee", "on", "--mitsuba", "off",
            "--json"]
    from jaxpt.parallel import workers

    started, start = [], workers.WorkerPool.start
    monkeypatch.setattr(workers.WorkerPool, "start",
                        lambda pool, x64: (started.append(len(pool.procs)), start(pool, x64))[1])
    assert bench.main([*args, "--workers", "2", "--reference", str(ref), "--target", "0.002",
                       "--max-seconds", "60"]) == 0
    assert started == [0, 2]  # the processes started for the first run, and served the second
    out = json.loads(capsys.readouterr().out)
    (w,), (t,) = out["runs"], out["time_to_error"]
    assert w["workers"] == 2 and w["devices"] == 2 and w["spp"] == 4 and w["samples_per_second"] > 0
    assert t["workers"] == 2 and t["seconds"] is not None and 0 < t["seconds"] <= 60
    assert t["relmse"] <= 0.002 and t["spp"] > 0 and len(t["trace"]) >= 2
    spp, secs, err = zip(*t["trace"], strict=True)
    assert list(spp) == sorted(spp) and list(secs) == sorted(secs) and err[-1] == t["relmse"]
    assert spp[-1] == t["spp"] and secs[-1] == pytest.approx(t["seconds"], abs=1e-3)
    assert bench.main([*args, "--devices", "one"]) == 0
    (d,) = json.loads(capsys.readouterr().out)["runs"]
    assert d["workers"] is None and w["spp_per_pass"] == 2 and d["spp_per_pass"] == 4
    # a step (Mitsuba's increment in time to error) is one sub-pass per worker, as per device
    assert w["spp_per_step"] == 4 and d["spp_per_step"] == 4
    assert w["segments_per_sample"] == pytest.approx(d["segments_per_sample"], rel=1e-12)
    np.testing.assert_allclose(w["image_mean"], d["image_mean"], rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# The Mitsuba translation (dicts only)
# ---------------------------------------------------------------------------------------------

def test_cornell_translates_to_the_same_scene():
    desc = load_scene(bundled_scene())
    d, notes = peer_mitsuba.scene_dict(desc)
    assert notes == []  # all diffuse: nothing approximated
    shapes = {k: v for k, v in d.items() if k.startswith("object_")}
    assert len(shapes) == len(desc.objects)
    cam = desc.camera
    assert d["sensor"]["fov"] == pytest.approx(2 * cam.fovy) and d["sensor"]["fov_axis"] == "y"
    assert d["sensor"]["film"]["width"] == cam.width and d["sensor"]["film"]["height"] == cam.height
    assert d["integrator"] == {"type": "path", "max_depth": cam.depth}
    emitters = [(i, v) for i, v in enumerate(shapes.values()) if "emitter" in v]
    assert emitters
    for i, v in emitters:
        m = desc.materials[desc.objects[i].material]
        assert v["emitter"]["radiance"]["value"] == pytest.approx([m.emittance * c for c in m.rgb])
    for i, v in enumerate(shapes.values()):
        if v["type"] == "cube":  # Mitsuba's cube spans [-1, 1]: half our unit cube's scale
            ours = np.asarray(peer_mitsuba.object_to_world(desc.objects[i].frame(0)))
            theirs = np.asarray(v["to_world"])
            assert np.allclose(theirs[:3, :3], 0.5 * ours[:, :3])
            assert np.allclose(theirs[:3, 3], ours[:, 3])


def test_translation_of_lobes_and_lens():
    text = """
MATERIAL 0
RGB 0.5 0.5 0.5
SPECEX 20
SPECRGB 1 1 1
REFL 1
MATERIAL 1
RGB 1 1 1
REFR 1
REFRIOR 1.5
CAMERA
RES 4 4
FOVY 30
ITERATIONS 1
DEPTH 5
FILE x.png
APERTURE 0.2
FOCAL 7
frame 0
EYE 0 0 5
VIEW 0 0 -1
UP 0 1 0
OBJECT 0
sphere
material 0
frame 0
TRANS 0 0 0
ROTAT 0 0 0
SCALE 2 2 2
OBJECT 1
sphere
material 1
frame 0
TRANS 1 0 0
ROTAT 0 0 0
SCALE 1 1 1
"""
    desc = parse_scene(text)
    d, notes = peer_mitsuba.scene_dict(desc)
    assert d["sensor"]["type"] == "thinlens"
    assert d["sensor"]["aperture_radius"] == pytest.approx(0.2)
    assert d["sensor"]["focus_distance"] == pytest.approx(7)
    glossy = d["object_0"]["bsdf"]
    assert glossy["bsdf"]["type"] == "roughconductor"
    assert glossy["bsdf"]["alpha"] == pytest.approx(math.sqrt(2 / 82))
    assert any("Beckmann" in n for n in notes)
    assert d["object_0"]["radius"] == pytest.approx(1.0)  # SCALE 2 of a diameter-1 sphere
    assert d["object_1"]["bsdf"]["type"] == "dielectric"
    assert d["object_1"]["bsdf"]["int_ior"] == pytest.approx(1.5)


def test_media_translate_to_volpath_homogeneous_media():
    """The bundled medium scene: volpath, a homogeneous medium inside each SCATTER 1 object with
    sigma_t = sigma_a + sigma_s per channel (as scale x RGB in [0, 1]) and albedo sigma_s / sigma_t;
    the index-matched smoke box is a null BSDF, the milky sphere a dielectric; nothing else is
    in a medium, so no exterior is set and the conventions that differ are in the notes."""
    desc = load_scene(SCENES / "medium.txt")
    d, notes = peer_mitsuba.scene_dict(desc)
    assert d["integrator"] == {"type": "volpath", "max_depth": desc.camera.depth}
    assert "medium" not in d["sensor"]
    assert any("DEPTH" in n for n in notes) and any("spectral MIS" in n for n in notes)
    for i, o in enumerate(desc.objects):
        shape, m = d[f"object_{i}"], desc.materials[o.material]
        assert "exterior" not in shape
        if m.scatter != 1.0:
            assert "interior" not in shape
            continue
        med = shape["interior"]
        assert med["type"] == "homogeneous" and med["phase"] == {"type": "isotropic"}
        st = np.asarray(m.abscoeff) + m.rsctcoeff
        got = np.asarray(med["sigma_t"]["value"]) * med["scale"]
        np.testing.assert_allclose(got, st, rtol=1e-12)
        assert max(med["sigma_t"]["value"]) == pytest.approx(1.0)
        np.testing.assert_allclose(med["albedo"]["value"], m.rsctcoeff / st, rtol=1e-12)
        if m.refr == 0:
            assert shape["bsdf"] == {"type": "null"}
        else:
            assert shape["bsdf"]["type"] == "dielectric" and shape["bsdf"]["int_ior"] == pytest.approx(m.ior)


def test_media_nesting_sets_exteriors_and_the_camera_medium():
    """A clear glass ball and a diffuse ball inside a fog sphere that also holds the camera: both
    balls get the fog as their exterior (the ball of glass no interior: it is clear), the sensor
    starts in the fog, and a purely absorbing medium has albedo 0 (Mitsuba renders this scene
    without NaN: checked by hand, Mitsuba is not a test dependency)."""
    mats = ("RGB 0.5 0.5 0.5", "RGB 0 0 0\nSCATTER 1\nABSCOEFF 0.3 0 0\nRSCTCOEFF 0",
            "RGB 1 1 1\nREFR 1\nREFRIOR 1.5", "RGB 1 1 1\nEMITTANCE 2")
    objs = (("sphere", 1, "0 0 0", 20), ("sphere", 2, "1 0 0", 1), ("sphere", 0, "-1 0 0", 1),
            ("cube", 3, "0 30 0", 1))
    text = "".join(f"MATERIAL {i}\n{m}\n" for i, m in enumerate(mats))
    text += ("CAMERA\nRES 4 4\nFOVY 30\nITERATIONS 1\nDEPTH 5\nFILE x.png\n"
             "frame 0\nEYE 0 0 5\nVIEW 0 0 -1\nUP 0 1 0\n")
    text += "".join(f"OBJECT {i}\n{kind}\nmaterial {m}\nframe 0\nTRANS {t}\nROTAT 0 0 0\nSCALE {c} {c} {c}\n"
                    for i, (kind, m, t, c) in enumerate(objs))
    desc = parse_scene(text)
    d, _ = peer_mitsuba.scene_dict(desc)
    fog = d["object_0"]["interior"]
    assert d["object_0"]["bsdf"] == {"type": "null"} and "exterior" not in d["object_0"]
    assert fog["albedo"]["value"] == [0.0, 0.0, 0.0] and fog["scale"] == pytest.approx(0.3)
    # Mitsuba's volpath gives NaN for a channel of zero extinction beside non-zero ones: floored
    floor = peer_mitsuba.MIN_EXTINCTION
    assert fog["sigma_t"]["value"] == pytest.approx([1.0, floor, floor])
    assert d["sensor"]["medium"] == fog
    for i in (1, 2):
        assert d[f"object_{i}"]["exterior"] == fog and "interior" not in d[f"object_{i}"]
    assert "exterior" not in d["object_3"]  # the light is outside the fog


def test_mitsuba_time_to_error_reads_its_points_as_jaxpt_does(monkeypatch):
    """``peer_time_to_error`` (Mitsuba's side of the bench) without Mitsuba: a stand-in renderer
    whose images are the reference plus noise of relMSE 0.089 per increment. A warm-up render
    with its own seed, then increments with seeds 0, 1, ... averaged until relMSE <= target, or
    the time limit."""
    ref = np.ones((8, 8, 3))
    seeds = []

    def fake_render(mi_scene, spps, seed0):
        seeds.append(seed0)
        return [ref + np.random.default_rng(seed0).normal(0, 0.3, ref.shape)], [0.5]

    monkeypatch.setattr(peer_mitsuba, "render_mitsuba", fake_render)
    r = peer_mitsuba.peer_time_to_error(None, ref, increment=4, target=1e-2, max_seconds=100)
    n = len(seeds) - 1
    assert seeds == [50_000, *range(n)] and 5 <= n <= 20  # about 9 increments
    assert r["relmse"] <= 1e-2 and r["spp"] == 4 * n and r["seconds"] == pytest.approx(0.5 * n)
    seeds.clear()
    r = peer_mitsuba.peer_time_to_error(None, ref, increment=4, target=1e-9, max_seconds=2)
    assert r["seconds"] is None and r["spp"] == 16 and "not reached in 2" in r["note"]


def test_every_bench_option_has_help():
    """``jaxpt bench --help`` explains every option (none is listed bare)."""
    actions = [a for a in bench._parser()._actions if a.option_strings and a.dest != "help"]
    bare = [a.option_strings[0] for a in actions if not (a.help or "").strip()]
    assert not bare, f"options without help text: {bare}"
    assert {"--resolution", "--variants", "--nee", "--target", "--max-seconds", "--json"} <= {
        a.option_strings[0] for a in actions}



def test_bench_refuses_a_bad_list_value_before_running(capsys):
    """Every value of the comma lists is checked before the first run (``--nee yes`` used to
    run as ``off``), with the library's message (jaxpt.options.check)."""
    for flag, value, name in (("--nee", "on,yes", "nee"), ("--variants", "regen,nope", "variant"),
                              ("--rng", "sobol,nope", "rng"), ("--fences", "maybe", "fences")):
        with pytest.raises(SystemExit):
            bench.main(["--mitsuba", "off", flag, value])
        err = capsys.readouterr().err
        bad = value.split(",")[-1]
        assert f"{flag}: unknown {name} {bad!r}; expected one of" in err, err
