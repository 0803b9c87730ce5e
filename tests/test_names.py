"""One name per quantity: the random seed is ``key`` (``--key``, ``"key"``), the output path
``output`` (``CameraDesc.output``, ``--output``, ``"output"``), the way camera derivatives are
formed ``gradient`` (``--gradient``, ``"gradient"``). The former names (``seed=``, ``--seed``,
``"seed"``; ``CameraDesc.file``, ``--out``; ``method=``, ``--method``, ``"method"``; ``--wrt
focal``) still work and give the same images: tiny box scenes, 8x8 pixels, 1-2 spp."""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest

from conftest import box_scene
from jaxpt import build_scene, options, parse_scene, read_image
from jaxpt.cli import main as cli

DOF = box_scene(res=(8, 8), spp=1, depth=2, camera_extra="FOCAL 9\nAPERTURE 0.4")


def _cli_json(argv, capsys) -> dict:
    assert cli.main([*argv, "--json", "--no-cache"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def test_renamed_replaces_a_former_keyword_with_a_warning():
    """``options.renamed``: the former name becomes the current one (and wins over it), with a
    DeprecationWarning naming the function; every former name has a current one."""
    with pytest.warns(DeprecationWarning, match="convergence: seed= is deprecated; use key="):
        assert options.renamed({"key": 0, "seed": 3}, ("seed",), "convergence") == {"key": 3}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert options.renamed({"key": 1}, ("seed",), "convergence") == {"key": 1}
    assert set(options.FORMER_KEYWORDS.values()) == {"key", "gradient", "spp", "focus_distance", "output"}


def test_camera_output_and_its_former_name_file():
    """FILE lands in ``CameraDesc.output``; ``file`` still constructs, replaces and reads (with a
    DeprecationWarning), and ``with_camera(file=)`` is ``with_camera(output=)``."""
    desc = parse_scene(box_scene(res=(8, 8), spp=1))
    c = desc.camera
    assert c.output == "out.exr"
    with pytest.warns(DeprecationWarning, match="CameraDesc.file is deprecated; use .output"):
        assert c.file == "out.exr"
    with pytest.warns(DeprecationWarning, match="file= is deprecated; use output="):
        assert dataclasses.replace(c, file="a.png").output == "a.png"
    with pytest.warns(DeprecationWarning, match="with_camera: file= is deprecated"):
        old = desc.with_camera(file="b.png")
    assert old == desc.with_camera(output="b.png")


def test_cli_key_and_output_equal_their_former_spellings(tmp_path, monkeypatch, capsys):
    """``--key 3 --output a.exr`` and ``--seed 3 --out b.exr`` render the same image bit for bit;
    the report gives the key as ``"key"`` and, for old readers, ``"seed"``."""
    (tmp_path / "box.txt").write_text(box_scene(res=(8, 8), spp=2, depth=2))
    monkeypatch.chdir(tmp_path)
    common = ["render", "box.txt", "--no-nee", "--quiet"]
    new = _cli_json([*common, "--key", "3", "--output", "a.exr"], capsys)
    old = _cli_json([*common, "--seed", "3", "--out", "b.exr"], capsys)
    _cli_json([*common, "--key", "4", "--output", "c.exr"], capsys)
    assert (new["key"], new["seed"], new["output"]) == (3, 3, "a.exr")
    assert (old["key"], old["seed"], old["output"]) == (3, 3, "b.exr")
    a, b, c = (read_image(tmp_path / n) for n in ("a.exr", "b.exr", "c.exr"))
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    assert not np.array_equal(a, c)  # the key is used


def test_cli_grad_gradient_and_wrt_equal_their_former_spellings(tmp_path, monkeypatch, capsys):
    """``grad --wrt focus_distance --gradient naive --key 1 --output d.exr`` and ``--wrt focal
    --method naive --seed 1 --out e.exr`` ask the library for the same derivative (the call is
    recorded, not rendered: the library's aliases are rendered below) and write it alike; the
    report keeps ``"method"`` and ``"seed"`` beside ``"gradient"`` and ``"key"``."""
    import jaxpt.grad

    calls = []

    def recorded(scene, wrt, **kw):
        calls.append((wrt, kw))
        img = np.full((8, 8, 3), 0.25, np.float32)
        return img, img * kw["key"]

    monkeypatch.setattr(jaxpt.grad, "camera_gradient", recorded)
    (tmp_path / "dof.txt").write_text(DOF)
    monkeypatch.chdir(tmp_path)
    new = _cli_json(["grad", "dof.txt", "--wrt", "focus_distance", "--gradient", "naive", "--key", "1",
                     "--output", "d.exr"], capsys)
    old = _cli_json(["grad", "dof.txt", "--wrt", "focal", "--method", "naive", "--seed", "1",
                     "--out", "e.exr"], capsys)
    assert calls[0] == calls[1] and calls[0][0] == "focus_distance"
    assert (calls[0][1]["gradient"], calls[0][1]["key"]) == ("naive", 1)
    for rep in (new, old):
        assert (rep["gradient"], rep["method"], rep["key"], rep["seed"]) == ("naive", "naive", 1, 1)
    assert (new["output"], old["output"]) == ("d.exr", "e.exr")
    d, e = read_image(tmp_path / "d.exr"), read_image(tmp_path / "e.exr")
    assert np.array_equal(d.view(np.uint32), e.view(np.uint32))


def test_camera_gradient_method_is_gradient(monkeypatch):
    """``camera_gradient(method=)`` is ``gradient=`` (with a DeprecationWarning): render is asked
    for the same derivative (recorded: the renders themselves are exercised by test_grad)."""
    import jax.numpy as jnp

    import jaxpt.grad

    calls = []

    def recorded(scene, **kw):
        calls.append(kw)
        return jnp.full((8, 8, 3), 2.0) * scene.camera.focus_distance

    monkeypatch.setattr(jaxpt.grad, "render", recorded)
    scene = build_scene(parse_scene(DOF))
    img, d = jaxpt.grad.focus_gradient(scene, spp=1, key=2, gradient="naive", depth=1)
    with pytest.warns(DeprecationWarning, match="camera_gradient: method= is deprecated; use gradient="):
        img_old, d_old = jaxpt.grad.focus_gradient(scene, spp=1, key=2, method="naive", depth=1)
    assert calls[0] == calls[1] and (calls[0]["gradient"], calls[0]["key"]) == ("naive", 2)
    assert np.array_equal(img, img_old) and np.array_equal(d, d_old) and d.max() == 2.0


def test_convergence_seed_is_key():
    """``convergence(seed=)`` is ``key=`` (with a DeprecationWarning): the same points; the
    report gives ``"key"`` and ``"reference_key"``, and ``"seed"`` and ``"reference_seed"`` too."""
    from jaxpt.converge import convergence, reference_key, reference_seed

    desc = parse_scene(box_scene(res=(8, 8), spp=1, depth=2))
    ref = np.full((8, 8, 3), 0.1)
    new = convergence(desc, spp_points=[1, 2], reference=ref, key=5, nee=False)
    with pytest.warns(DeprecationWarning, match="convergence: seed= is deprecated; use key="):
        old = convergence(desc, spp_points=[1, 2], reference=ref, seed=5, nee=False)
    assert [p["relmse"] for p in new["points"]] == [p["relmse"] for p in old["points"]]
    assert (new["key"], new["seed"], old["key"]) == (5, 5, 5)
    assert new["reference_key"] is None and new["reference_seed"] is None
    assert reference_seed is reference_key


def test_check_salt_and_its_former_flag_seed(capsys):
    """``jaxpt check --salt S`` (the seed set of the battery) is also written ``--seed``; the JSON
    gives ``"salt"`` and ``"seed"``. No case matches here, so nothing renders."""
    from jaxpt.tools import check

    for flag in ("--salt", "--seed"):
        check.main(["--case", "no-such-case", flag, "7", "--json"])
        rep = json.loads(capsys.readouterr().out)
        assert (rep["salt"], rep["seed"], rep["cases"]) == (7, 7, [])
