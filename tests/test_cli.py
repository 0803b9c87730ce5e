"""The command line, run as users run it: ``python -m jaxpt`` in a fresh process, in a temporary
directory, on tiny scenes (16x16 px, 2 spp, depth 3). Each rendering process pays a JAX
compilation, so few processes are started and each checks several things."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import jaxpt
from jaxpt import read_image
from jaxpt.cli import main as cli

_MATERIALS = """\
MATERIAL 0 // white diffuse
RGB .8 .8 .8
EMITTANCE 0

MATERIAL 1 // red diffuse
RGB .63 .06 .04

MATERIAL 2 // light
RGB 1 1 1
EMITTANCE 15
"""

_WALLS = [  # (kind, material, TRANS, ROTAT, SCALE)
    ("cube", 0, "0 0 0", "0 0 90", ".01 10 10"),  # floor
    ("cube", 0, "0 5 -5", "0 90 0", ".01 10 10"),  # back
    ("cube", 0, "0 10 0", "0 0 90", ".01 10 10"),  # ceiling
    ("cube", 1, "-5 5 0", "0 0 0", ".01 10 10"),  # left
    ("cube", 0, "5 5 0", "0 0 0", ".01 10 10"),  # right
    ("cube", 2, "0 9.8 0", "0 0 90", ".3 3 3"),  # light
]


def box_scene(file: str = "box.bmp", *, res: str = "16 16", spp: int = 2, moving_sphere: bool = False,
              sphere_material: int = 0) -> str:
    """A small Cornell-like box; ``moving_sphere`` gives it a second frame."""
    text = _MATERIALS + f"""
CAMERA
RES {res}
FOVY 25
ITERATIONS {spp}
FILE {file}
DEPTH 3
frame 0
EYE 0 4.5 12
VIEW 0 0 -1
UP 0 1 0
"""
    for i, (kind, mat, t, r, s) in enumerate(_WALLS):
        text += f"\nOBJECT {i}\n{kind}\nmaterial {mat}\nframe 0\nTRANS {t}\nROTAT {r}\nSCALE {s}\n"
    n = len(_WALLS)
    text += (f"\nOBJECT {n}\nsphere\nmaterial {sphere_material}\n"
             "frame 0\nTRANS -2 2 0\nROTAT 0 0 0\nSCALE 3 3 3\n")
    if moving_sphere:
        text += "frame 1\nTRANS 2 2 0\nROTAT 0 0 0\nSCALE 3 3 3\n"
    return text


def run_cli(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    # The child imports the same jaxpt as this process (installed or source tree).
    root = str(Path(jaxpt.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("JAXPT_TRACEBACK", None)
    return subprocess.run([sys.executable, "-m", "jaxpt", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_render_json_scene_form_and_bmp_to_png(tmp_path):
    (tmp_path / "box.txt").write_text(box_scene("out/box.bmp", res="8 8", spp=1))
    r = run_cli("render", "scene=box.txt", "--resolution", "16x12", "--spp", "2", "--depth", "3",
                "--key", "3", "--light-sampling", "solid_angle", "--json", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    rep = json.loads(r.stdout)  # stdout holds the JSON object and nothing else
    for key in ("scene", "output", "width", "height", "spp", "depth", "key", "seed", "frame", "seconds",
                "compile_seconds", "render_seconds", "samples_per_second", "device", "features",
                "nonfinite_samples", "segments_per_second", "variant", "pool_size", "filter", "nee"):
        assert key in rep, key
    assert rep["scene"] == "box.txt"
    assert (rep["width"], rep["height"], rep["spp"], rep["depth"], rep["key"], rep["frame"]) == (
        16, 12, 2, 3, 3, 0)
    assert rep["seed"] == rep["key"]  # the former name of the key
    assert rep["output"] == str(Path("out") / "box.png")
    assert rep["variant"] == "regen" and rep["filter"] == "box" and rep["nee"] is True
    assert rep["light_sampling"] == "solid_angle"
    assert isinstance(rep["pool_size"], int) and rep["pool_size"] >= 1
    assert isinstance(rep["device"], str) and rep["device"]
    assert {"shape:cube", "shape:sphere", "lobe:diffuse", "emitter:cube"} <= set(rep["features"])
    assert rep["features"] == sorted(rep["features"])
    assert rep["nonfinite_samples"] == 0
    assert rep["seconds"] >= rep["compile_seconds"] + rep["render_seconds"] > 0
    assert rep["samples_per_second"] == pytest.approx(16 * 12 * 2 / rep["render_seconds"], rel=1e-6)
    assert rep["segments_per_second"] > rep["samples_per_second"]  # every camera ray hits the box
    # The legacy .bmp name is written as .png beside it, with a warning.
    assert "warning" in r.stderr and "box.png" in r.stderr
    assert not (tmp_path / "out" / "box.bmp").exists()
    img = read_image(tmp_path / "out" / "box.png")
    assert img.shape == (12, 16, 3)
    assert np.isfinite(img).all() and img.mean() > 0.01


def test_cpu_render_uses_one_device_per_core(tmp_path, monkeypatch):
    """XLA runs one program on one core: the CLI gives JAX one CPU device per core and renders
    one pool per device; JAXPT_CPU_DEVICES=1 (or a host device count the user forced) keeps one
    device. The image is the same to float re-association (each sample's radiance is identical;
    only the order of the sums differs), and writing the image so far after each pass
    (``--write-every``) leaves it as it is."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", res="8 8", spp=4))
    # No host device count forced; the suite's codegen flag (conftest.py) stays.
    suite_flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                           if "xla_force_host_platform_device_count" not in f)
    monkeypatch.setenv("XLA_FLAGS", suite_flags)
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    reps, imgs = {}, {}
    for n in ("3", "1"):
        monkeypatch.setenv("JAXPT_CPU_DEVICES", n)
        r = run_cli("render", "box.txt", "--json", "--quiet", "--output", f"b{n}.exr", "--write-every",
                    "1e-9", "--spp-per-pass", "1", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        reps[n], imgs[n] = json.loads(r.stdout), read_image(tmp_path / f"b{n}.exr")
    assert reps["3"]["devices"] == 3 and sum(reps["3"]["spp_per_device"]) == 4
    for n, devices in (("3", 3), ("1", 1)):  # --write-every: the image so far after every pass but the last
        assert reps[n]["checkpoints"] == -(-4 // devices) - 1, reps[n]  # passes: 1 spp per device
    assert reps["1"]["devices"] == 1
    np.testing.assert_allclose(imgs["3"], imgs["1"], rtol=1e-5, atol=1e-6)
    monkeypatch.setenv("JAXPT_CPU_DEVICES", "two")
    r = run_cli("render", "box.txt", "--quiet", "--output", "x.exr", cwd=tmp_path)
    assert r.returncode == 2 and "JAXPT_CPU_DEVICES='two'" in r.stderr
    assert not (tmp_path / "x.exr").exists()
    monkeypatch.delenv("JAXPT_CPU_DEVICES")
    monkeypatch.setenv("XLA_FLAGS", f"{suite_flags} --xla_force_host_platform_device_count=2".strip())
    r = run_cli("render", "box.txt", "--json", "--quiet", "--output", "f.exr", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["devices"] == 1


def test_all_frames_exr(tmp_path):
    (tmp_path / "anim.txt").write_text(box_scene("ignored.png", moving_sphere=True))
    r = run_cli("render", "anim.txt", "--all-frames", "--output", "anim.exr", "--filter", "tent",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["anim.0.exr", "anim.1.exr", "anim.txt"]
    imgs = [read_image(tmp_path / f"anim.{k}.exr") for k in (0, 1)]
    for img in imgs:
        assert img.shape == (16, 16, 3) and img.dtype == np.float32
        assert np.isfinite(img).all() and img.mean() > 0.01
    # The sphere moved from the left half of the image to the right half.
    assert not np.array_equal(imgs[0], imgs[1])
    assert "anim.0.exr" in r.stdout and "anim.1.exr" in r.stdout


def _scene_error_checks(r, scene: str, reason: str):
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    assert r.stdout == ""
    lines = [ln for ln in r.stderr.splitlines() if f"{scene}:" in ln]
    assert len(lines) == 1, r.stderr
    msg = lines[0][lines[0].index(f"{scene}:"):]
    head, _, rest = msg.partition(": ")
    assert head.split(":")[1].isdigit(), msg  # FILE:LINE:
    assert reason in rest, msg
    return int(head.split(":")[1])


def test_rejected_scene_writes_nothing(tmp_path):
    # A material that does not exist: rejected by the parser, with its line.
    text = box_scene("bad.png", sphere_material=12)
    (tmp_path / "bad.txt").write_text(text)
    r = run_cli("render", "bad.txt", "--json", cwd=tmp_path)
    line = _scene_error_checks(r, "bad.txt", "refers to MATERIAL 12")
    assert text.splitlines()[line - 1].strip() == "material 12"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.txt"]

    # A zero scale, with an existing output file: the file is left as it was.
    (tmp_path / "keep.png").write_bytes(b"not touched")
    zero = box_scene("keep.png").replace("SCALE 3 3 3", "SCALE 3 0 3")
    (tmp_path / "zero.txt").write_text(zero)
    r = run_cli("render", "scene=zero.txt", cwd=tmp_path)
    line = _scene_error_checks(r, "zero.txt", "SCALE has a zero component")
    assert zero.splitlines()[line - 1].startswith("SCALE 3 0 3")
    assert (tmp_path / "keep.png").read_bytes() == b"not touched"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.txt", "keep.png", "zero.txt"]


def test_bad_arguments_exit_2(tmp_path, monkeypatch, capsys):
    """Usage errors exit 2 with a message and write nothing: checked in process through
    ``cli.main`` (no interpreter start-up per case), and once in a real process."""
    (tmp_path / "box.txt").write_text(box_scene("box.png"))
    monkeypatch.chdir(tmp_path)
    for args, what in ((["--resolution", "16x"], "--resolution"),
                       (["--resolution", "0x16"], "--resolution"),
                       (["--spp", "0"], "--spp"),
                       (["--frame", "1", "--all-frames"], "--all-frames"),
                       (["--frame", "7"], "frame 7 does not exist"),
                       (["--filter", "lanczos"],
                        "--filter: unknown filter 'lanczos'; expected one of 'box', 'tent', 'gaussian'"),
                       (["--light-sampling", "cone"], "--light-sampling")):
        assert cli.main(["render", "box.txt", *args]) == 2, args
        err = capsys.readouterr().err
        assert what in err, (args, err)
        assert "Traceback" not in err
    r = run_cli("render", "missing.txt", cwd=tmp_path)
    assert r.returncode == 2 and "missing.txt" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.txt"]


def test_info(tmp_path):
    (tmp_path / "anim.txt").write_text(box_scene("anim.bmp", moving_sphere=True))
    r = run_cli("info", "anim.txt", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["objects"] == 7 and rep["objects_by_kind"] == {"cube": 6, "sphere": 1}
    assert rep["materials"] == 3 and rep["lights"] == 1 and rep["frames"] == 2
    assert (rep["width"], rep["height"], rep["spp"], rep["depth"]) == (16, 16, 2, 3)
    assert rep["output"] == "anim.png"
    assert rep["features"] == ["emitter:cube", "lobe:diffuse", "shape:cube", "shape:sphere"]

    # Plain text, on the bundled default scene (the seed's Cornell box).
    r = run_cli("info", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = dict(ln.split(None, 1) for ln in r.stdout.splitlines())
    assert out["resolution"] == "800x800" and out["spp"] == "5000" and out["lights"] == "1"
    assert out["objects"].startswith("9 ") and "test.png" in out["output"]
    assert "shape:sphere" in out["features"]
    assert list(tmp_path.iterdir()) == [tmp_path / "anim.txt"]


class _FakeSession:
    """Stands in for RenderSession: one-spp passes, and a Ctrl-C arrives during the second."""

    def __init__(self, scene, *, spp, **kw):
        self.spp, self.spp_done = spp, 0
        self.compile_seconds, self.render_seconds = 0.0, 0.0
        self.nonfinite_samples, self.segments = 0, 0
        self.features = ("shape:cube",)
        self.cfg = SimpleNamespace(pool_size=1)
        self.shape = (scene.camera.height, scene.camera.width, 3)

    def compile(self):
        return 0.0

    def passes(self):
        while self.spp_done < self.spp:
            if self.spp_done == 1:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)  # the handler runs here; the pass still completes
            self.spp_done += 1
            self.render_seconds += 0.1
            yield SimpleNamespace(spp_done=self.spp_done, nonfinite=0, seconds=0.1)

    def image(self):
        return np.full(self.shape, 0.25 * self.spp_done, np.float32)


class _PassSession(_FakeSession):
    """One-spp passes, no Ctrl-C; each pass ends 0.6 s (of a fake clock) after the last."""

    @property
    def done(self):
        return self.spp_done >= self.spp

    def passes(self):
        while self.spp_done < self.spp:
            self.spp_done += 1
            _CLOCK[0] += 0.6
            yield SimpleNamespace(spp_done=self.spp_done, nonfinite=0, seconds=0.6)


_CLOCK = [0.0]


def test_write_every_writes_the_image_so_far(tmp_path, monkeypatch, capsys):
    """``--write-every 1``: after the first pass to end at least a second after the last write
    (passes end every 0.6 s: after passes 2, 4 and 6 of 8), the image so far replaces the
    output; then the final image. Without the flag only the final one is written."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", spp=8))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "RenderSession", _PassSession)
    monkeypatch.setattr(cli.time, "perf_counter", lambda: _CLOCK[0])
    writes = []
    real_write = cli.write_image

    def spy(path, img):
        writes.append(float(np.mean(img)))
        return real_write(path, img)

    monkeypatch.setattr(cli, "write_image", spy)
    assert cli.main(["render", "box.txt", "--json", "--write-every", "1"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert writes == [0.5, 1.0, 1.5, 2.0] and rep["checkpoints"] == 3
    assert np.allclose(read_image(tmp_path / "box.exr"), 2.0)
    writes.clear()
    assert cli.main(["render", "box.txt", "--json"]) == 0
    assert writes == [2.0] and json.loads(capsys.readouterr().out)["checkpoints"] == 0
    for bad in ("0", "-1", "x"):
        assert cli.main(["render", "box.txt", "--write-every", bad]) == 2
        assert "--write-every" in capsys.readouterr().err


def test_ctrl_c_writes_the_passes_done(tmp_path, monkeypatch, capsys):
    (tmp_path / "box.txt").write_text(box_scene("box.exr", spp=8))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "RenderSession", _FakeSession)
    handler = signal.getsignal(signal.SIGINT)
    rc = cli.main(["render", "box.txt", "--json"])
    cap = capsys.readouterr()
    assert rc == 130, cap.err
    assert "interrupted" in cap.err and "2 of 8 spp" in cap.err
    rep = json.loads(cap.out)
    assert rep["interrupted"] is True and rep["spp"] == 2 and rep["spp_requested"] == 8
    img = read_image(tmp_path / "box.exr")
    assert img.shape == (16, 16, 3) and np.allclose(img, 0.5)
    assert signal.getsignal(signal.SIGINT) is handler  # restored


def test_render_stops_at_the_target_relmse(tmp_path):
    """``--target-relmse``: the render stops after the first pass whose estimated relMSE (from the
    passes, no reference) is at most the target, long before the scene's spp; the JSON reports
    it. It refuses ``--workers`` (their images arrive at the end), writing nothing."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", res="8 8", spp=100000))
    r = run_cli("render", "box.txt", "--target-relmse", "0.02", "--spp-per-pass", "2", "--json", "--quiet",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["target_relmse"] == 0.02 and rep["reached_target"] is True
    assert 0 < rep["estimated_relmse"] <= 0.02
    assert 8 <= rep["spp"] < 100000 and rep["spp_requested"] == 100000 and not rep["interrupted"]
    assert read_image(tmp_path / "box.exr").shape == (8, 8, 3)
    r = run_cli("render", "box.txt", "--json", "--quiet", "--spp", "2", "--output", "plain.exr", cwd=tmp_path)
    rep = json.loads(r.stdout)
    assert rep["target_relmse"] is None and rep["estimated_relmse"] is None and rep["reached_target"] is False
    r = run_cli("render", "box.txt", "--target-relmse", "0.02", "--workers", "2", "--output", "w.exr",
                cwd=tmp_path)
    assert r.returncode == 2 and "--target-relmse" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "w.exr").exists()
