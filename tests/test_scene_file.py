"""The scene-file parser: the seed file, lexical rules, frames, meshes and every bad input."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from jaxpt.errors import SceneError
from jaxpt.io.scene_file import load_scene, parse_scene

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
SEED = Path("/work/shared/seed/sampleScene.txt")
if not SEED.exists():
    SEED = ROOT.parent / "shared" / "seed" / "sampleScene.txt"

MAT = """MATERIAL 0
RGB 1 1 1
"""
CAM = """CAMERA
RES 20 10
FOVY 30
ITERATIONS 4
FILE out.png
frame 0
EYE 0 0 5
VIEW 0 0 -1
UP 0 1 0
"""
OBJ = """OBJECT 0
sphere
material 0
frame 0
TRANS 0 0 0
ROTAT 0 0 0
SCALE 1 1 1
"""


def good(*extra: str) -> str:
    return "\n".join([MAT, CAM, OBJ, *extra])


def err_of(text: str, name: str = "scene.txt", base_dir=".") -> SceneError:
    with pytest.raises(SceneError) as ei:
        parse_scene(text, base_dir=base_dir, source=name)
    return ei.value


def assert_at(e: SceneError, line: int, *words: str, name: str = "scene.txt") -> None:
    msg = str(e)
    assert msg.startswith(f"{name}:{line}: "), msg
    assert e.file == name and e.line == line
    for w in words:
        assert w in msg, (w, msg)


def line_of(text: str, needle: str, nth: int = 0) -> int:
    hits = [i for i, s in enumerate(text.split("\n"), start=1) if needle in s]
    return hits[nth]


# ---------------------------------------------------------------------------------------------
# Good files
# ---------------------------------------------------------------------------------------------


def test_seed_file_loads():
    d = load_scene(SEED)
    assert len(d.materials) == 10 and len(d.objects) == 9
    c = d.camera
    assert (c.width, c.height, c.fovy, c.spp, c.output) == (800, 800, 25.0, 5000, "test.bmp")
    assert (c.depth, c.focus_distance, c.aperture) == (8, 0.0, 0.0)
    f = c.frame(0)
    assert f.eye == (0.0, 4.5, 12.0) and f.view == (0.0, 0.0, -1.0) and f.up == (0.0, 1.0, 0.0)
    assert d.num_frames == 1
    assert d.source == str(SEED) and d.base_dir == SEED.parent

    m1, m3, m8, m9 = d.materials[1], d.materials[3], d.materials[8], d.materials[9]
    assert m1.rgb == (0.63, 0.06, 0.04)
    assert m3.specex == 20.0 and m3.refl == 1.0 and m3.ior == 2.0
    assert m8.emittance == 15.0 and m8.specrgb == (0.0, 0.0, 0.0) and m8.is_emitter
    assert (m9.refl, m9.refr, m9.ior) == (1.0, 1.0, 2.2)
    assert m9.abscoeff == (0.02, 5.1, 5.7) and m9.rsctcoeff == 13.0
    assert d.materials[0].ior == 0.0  # REFRIOR 0 in the seed, harmless with REFR 0

    floor, light = d.objects[0], d.objects[8]
    assert floor.kind == "cube" and floor.material == 0
    assert floor.frame(0).rotat == (0.0, 0.0, 90.0) and floor.frame(0).scale == (0.01, 10.0, 10.0)
    assert light.material == 8 and light.frame(0).trans == (0.0, 9.5, 0.0)
    assert [o.kind for o in d.objects[5:8]] == ["sphere"] * 3

    # Lines recorded: headers and frames
    text = SEED.read_text()
    assert c.line == line_of(text, "CAMERA")
    assert c.frames[0].line == line_of(text, "frame 0")
    assert d.objects[8].line == line_of(text, "OBJECT 8")
    assert d.materials[9].line == line_of(text, "MATERIAL 9")


def test_cornell_copy_is_the_seed():
    if SEED.exists():
        assert (SCENES / "cornell.txt").read_bytes() == SEED.read_bytes()


@pytest.mark.parametrize("path", sorted(SCENES.glob("*.txt")), ids=lambda p: p.name)
def test_every_bundled_scene_parses(path):
    d = load_scene(path)
    assert d.objects and d.materials
    assert any(m.is_emitter for m in d.materials)


def test_bundled_scene_features():
    assert load_scene(SCENES / "frames.txt").num_frames == 3
    dof = load_scene(SCENES / "dof.txt").camera
    assert dof.focus_distance > 0 and dof.aperture > 0
    glass = load_scene(SCENES / "glass.txt")
    assert any(m.refr == 1 and m.ior == 1.5 for m in glass.materials)
    glossy = load_scene(SCENES / "glossy.txt")
    assert {m.specex for m in glossy.materials if m.refl == 1} >= {10.0, 100.0, 1000.0}
    mirror = load_scene(SCENES / "mirror.txt")
    assert any(m.refl == 1 and m.specex == 0 for m in mirror.materials)


def test_defaults():
    d = parse_scene(good())
    m = d.materials[0]
    assert m.rgb == (1.0, 1.0, 1.0) and m.specex == 0 and m.specrgb == (1.0, 1.0, 1.0)
    assert (m.refl, m.refr, m.ior, m.scatter, m.emittance) == (0, 0, 1.0, 0, 0)
    assert d.camera.depth == 8 and d.camera.focus_distance == 0 and d.camera.aperture == 0
    assert isinstance(d.camera.width, int) and isinstance(d.camera.spp, int)
    assert d.source == "<string>"


def test_lexical_rules_crlf_tabs_comments_no_final_newline():
    text = good().rstrip("\n").replace(" ", "\t") + "   \t"
    text = "// leading comment\n" + text.replace("RGB\t1\t1\t1", "RGB\t.5 .25\t1   // a comment")
    text = text.replace("\n", "\r\n")
    d = parse_scene(text)
    assert d.materials[0].rgb == (0.5, 0.25, 1.0)
    assert d.camera.width == 20 and d.objects[0].kind == "sphere"
    assert d.objects[0].line == line_of(text.replace("\r\n", "\n"), "OBJECT\t0")


def test_comment_only_line_does_not_end_block_and_bom():
    text = "\ufeff" + good().replace("FOVY 30", "// the field of view\nFOVY 30")
    assert parse_scene(text).camera.fovy == 30


def test_extensions_and_specx_spellings():
    text = good().replace("FILE out.png", "FILE out.png\nDEPTH 3\nFOCAL 4.5\nAPERTURE .25")
    c = parse_scene(text).camera
    assert (c.depth, c.focus_distance, c.aperture) == (3, 4.5, 0.25)
    for kw in ("SPECX", "SPECEX"):
        assert parse_scene(good().replace("RGB 1 1 1", f"{kw} 12")).materials[0].specex == 12


def test_static_lines_in_any_order():
    text = good().replace("RES 20 10\nFOVY 30\nITERATIONS 4\nFILE out.png",
                          "FILE out.png\nITERATIONS 4\nFOVY 30\nRES 20 10")
    text = text.replace("sphere\nmaterial 0", "material 0\nsphere")
    d = parse_scene(text)
    assert d.camera.width == 20 and d.objects[0].kind == "sphere"


def test_scatter_material_parses():
    text = good().replace("RGB 1 1 1", "RGB 1 1 1\nSCATTER 1\nABSCOEFF .1 .2 .3\nRSCTCOEFF 2")
    m = parse_scene(text).materials[0]
    assert m.scatter == 1 and m.abscoeff == (0.1, 0.2, 0.3) and m.rsctcoeff == 2


def test_frames_and_last_frame_kept():
    obj = OBJ + "frame 1\nTRANS 1 2 3\nframe 2\nSCALE 2 2 2\nROTAT 0 45 0\n"
    cam = CAM + "frame 1\nEYE 0 0 6\nVIEW 0 0 -1\nUP 0 1 0\n"
    d = parse_scene("\n".join([MAT, cam, obj]))
    assert d.num_frames == 3
    o = d.objects[0]
    assert len(o.frames) == 3
    assert o.frame(1).trans == (1.0, 2.0, 3.0) and o.frame(1).scale == (1.0, 1.0, 1.0)
    assert o.frame(2).trans == (0.0, 0.0, 0.0) and o.frame(2).rotat == (0.0, 45.0, 0.0)
    assert o.frame(2).scale == (2.0, 2.0, 2.0)
    assert o.frame(7) == o.frame(2)
    c = d.camera
    assert c.frame(0).eye == (0.0, 0.0, 5.0) and c.frame(1).eye == (0.0, 0.0, 6.0)
    assert c.frame(2) == c.frame(1)
    text = "\n".join([MAT, cam, obj])
    assert o.frames[2].line == line_of(text, "frame 2")


def test_mesh_path_relative_to_scene_file(tmp_path, monkeypatch):
    sub = tmp_path / "scenes"
    (sub / "meshes").mkdir(parents=True)
    (sub / "meshes" / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (sub / "tetra.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    obj1 = OBJ.replace("OBJECT 0", "OBJECT 1").replace("sphere", "mesh meshes/tri.obj")
    obj2 = OBJ.replace("OBJECT 0", "OBJECT 2").replace("sphere", "tetra.obj")
    obj3 = OBJ.replace("OBJECT 0", "OBJECT 3").replace("sphere", "mesh\ntetra.obj")
    text = good(obj1, obj2, obj3)
    scene = sub / "s.txt"
    scene.write_text(text)
    monkeypatch.chdir(tmp_path.parent)  # the current directory must not matter
    d = load_scene(scene)
    o1, o2, o3 = d.objects[1:]
    assert o1.kind == "mesh" and o1.mesh == sub / "meshes" / "tri.obj"
    assert o1.mesh_line == line_of(text, "mesh meshes/tri.obj")
    assert o2.kind == "mesh" and o2.mesh == sub / "tetra.obj"
    assert o2.mesh_line == line_of(text, "tetra.obj")
    assert o3.kind == "mesh" and o3.mesh == sub / "tetra.obj"
    assert d.objects[0].mesh is None and d.objects[0].mesh_line is None


# ---------------------------------------------------------------------------------------------
# Bad input: each error names the file and the offending line
# ---------------------------------------------------------------------------------------------


BAD_LINE_CASES = [
    # (id, replace old -> new in good(), needle of the offending line, words in the message)
    ("unknown-keyword-material", ("RGB 1 1 1", "RGB 1 1 1\nSHINY 3"), "SHINY", ["unknown keyword", "SHINY"]),
    ("unknown-keyword-camera", ("FOVY 30", "FOVY 30\nZOOM 2"), "ZOOM", ["unknown keyword", "ZOOM"]),
    ("unknown-keyword-frame", ("UP 0 1 0", "UP 0 1 0\nROLL 3"), "ROLL", ["unknown keyword", "ROLL"]),
    ("case-hint", ("material 0", "Material 0"), "Material", ["case-sensitive", "'material'"]),
    ("too-few-values", ("RGB 1 1 1", "RGB 1 1"), "RGB", ["expected 3 values", "found 2"]),
    ("too-many-values", ("FOVY 30", "FOVY 30 40"), "FOVY", ["expected 1 value", "found 2"]),
    ("no-values", ("SCALE 1 1 1", "SCALE"), "SCALE", ["expected 3 values", "nothing"]),
    ("non-numeric", ("RGB 1 1 1", "RGB 1 x 1"), "RGB", ["expected a number", "'x'"]),
    ("nan", ("TRANS 0 0 0", "TRANS 0 nan 0"), "TRANS", ["finite", "'nan'"]),
    ("inf", ("EYE 0 0 5", "EYE 0 0 inf"), "EYE", ["finite", "'inf'"]),
    ("overflow", ("FOVY 30", "FOVY 1e999"), "FOVY", ["finite"]),
    ("res-float", ("RES 20 10", "RES 800.0 10"), "RES", ["integer", "'800.0'"]),
    ("res-zero", ("RES 20 10", "RES 0 10"), "RES", ["positive"]),
    ("res-negative", ("RES 20 10", "RES 20 -10"), "RES", ["positive"]),
    ("res-one-value", ("RES 20 10", "RES 20"), "RES", ["expected 2 values"]),
    ("iterations-zero", ("ITERATIONS 4", "ITERATIONS 0"), "ITERATIONS", ["[1, 2147483647]"]),
    ("iterations-float", ("ITERATIONS 4", "ITERATIONS 4.5"), "ITERATIONS", ["integer"]),
    ("fovy-90", ("FOVY 30", "FOVY 90"), "FOVY", ["(0, 90)"]),
    ("fovy-0", ("FOVY 30", "FOVY 0"), "FOVY", ["(0, 90)"]),
    ("fovy-negative", ("FOVY 30", "FOVY -5"), "FOVY", ["(0, 90)"]),
    ("depth-negative", ("FOVY 30", "FOVY 30\nDEPTH -1"), "DEPTH", [">= 0"]),
    ("depth-float", ("FOVY 30", "FOVY 30\nDEPTH 2.5"), "DEPTH", ["integer"]),
    ("focal-negative", ("FOVY 30", "FOVY 30\nFOCAL -1"), "FOCAL", [">= 0"]),
    ("aperture-negative", ("FOVY 30", "FOVY 30\nAPERTURE -0.1"), "APERTURE", [">= 0"]),
    ("scale-zero", ("SCALE 1 1 1", "SCALE 1 0 1"), "SCALE", ["zero", "cannot be inverted"]),
    ("rgb-range", ("RGB 1 1 1", "RGB 1 2 1"), "RGB", ["[0, 1]"]),
    ("refl-range", ("RGB 1 1 1", "REFL 1.5"), "REFL", ["[0, 1]"]),
    ("emittance-negative", ("RGB 1 1 1", "EMITTANCE -1"), "EMITTANCE", [">= 0"]),
    ("scatter-flag", ("RGB 1 1 1", "SCATTER 0.5"), "SCATTER", ["0 or 1"]),
    ("refr-needs-ior", ("RGB 1 1 1", "REFR 1\nREFRIOR 0"), "REFRIOR", ["REFRIOR must be > 0"]),
    ("material-id-order", ("MATERIAL 0", "MATERIAL 1"), "MATERIAL 1", ["expected MATERIAL 0"]),
    ("object-id-order", ("OBJECT 0", "OBJECT 2"), "OBJECT 2", ["expected OBJECT 0"]),
    ("material-id-nonint", ("MATERIAL 0", "MATERIAL a"), "MATERIAL a", ["integer id"]),
    ("missing-material", ("material 0", "material 12"), "material 12",
     ["OBJECT 0 refers to MATERIAL 12, but only 0..0 exist"]),
    ("material-nonint", ("material 0", "material x"), "material x", ["integer"]),
    ("frame-out-of-sequence", ("frame 0\nTRANS", "frame 1\nTRANS"), "frame 1", ["expected 'frame 0'"]),
    ("camera-frame-skip", ("UP 0 1 0", "UP 0 1 0\nframe 2\nEYE 0 0 1\nVIEW 0 0 -1\nUP 0 1 0"),
     "frame 2", ["expected 'frame 1'", "found 'frame 2'"]),
    ("camera-frame-missing-up", ("UP 0 1 0", "UP 0 1 0\nframe 1\nEYE 0 0 1\nVIEW 0 0 -1"),
     "frame 1", ["missing UP"]),
    ("unknown-object-type", ("sphere", "cylinder"), "cylinder", ["unknown object type", "'cylinder'"]),
    ("type-with-values", ("sphere", "sphere 2"), "sphere 2", ["no values"]),
    ("two-types", ("sphere", "sphere\ncube"), "cube", ["second type line"]),
    ("mesh-without-path", ("sphere", "mesh"), "mesh", ["needs a path"]),
    ("missing-obj", ("sphere", "mesh nothere.obj"), "mesh nothere.obj", ["not found", "nothere.obj"]),
    ("missing-bare-obj", ("sphere", "gone.obj"), "gone.obj", ["not found"]),
    ("duplicate-material-keyword", ("RGB 1 1 1", "RGB 1 1 1\nRGB 0 0 0"), "RGB 0 0 0",
     ["RGB given twice", "first at line 2"]),
    ("duplicate-specx-spellings", ("RGB 1 1 1", "SPECX 1\nSPECEX 2"), "SPECEX", ["twice"]),
    ("duplicate-camera-keyword", ("FOVY 30", "FOVY 30\nFOVY 20"), "FOVY 20", ["twice"]),
    ("duplicate-frame-keyword", ("TRANS 0 0 0", "TRANS 0 0 0\nTRANS 1 1 1"), "TRANS 1 1 1", ["twice"]),
    ("duplicate-object-material", ("material 0", "material 0\nmaterial 0"), "material 0", ["twice"]),
    ("frame-line-before-frame", ("FILE out.png", "FILE out.png\nEYE 1 2 3"), "EYE 1 2 3",
     ["per-frame", "frame 0"]),
    ("trans-before-frame", ("material 0", "material 0\nTRANS 1 1 1"), "TRANS 1 1 1", ["per-frame"]),
    ("stray-line-after-blank", ("RGB 1 1 1", "RGB 1 1 1\n\nREFL 1"), "REFL 1", ["block header"]),
    ("view-zero", ("VIEW 0 0 -1", "VIEW 0 0 0"), "VIEW 0 0 0", ["zero vector"]),
    ("up-parallel", ("UP 0 1 0", "UP 0 0 2"), "UP 0 0 2", ["parallel"]),
    ("frame-bad-number", ("frame 0\nTRANS", "frame x\nTRANS"), "frame x", ["expected 'frame 0'"]),
    ("camera-values", ("CAMERA", "CAMERA 1"), "CAMERA 1", ["no values"]),
    # Numbers that parse but that float32, or the renderer's use of them, cannot hold.
    ("emittance-beyond-float32", ("RGB 1 1 1", "RGB 1 1 1\nEMITTANCE 1e39"), "EMITTANCE",
     ["MATERIAL 0: EMITTANCE must lie in [0, 1e+30]", "float32", "found 1e39"]),
    ("emittance-overflows-sums", ("RGB 1 1 1", "RGB 1 1 1\nEMITTANCE 1e35"), "EMITTANCE",
     ["EMITTANCE must lie in [0, 1e+30]"]),
    ("focal-1e30", ("FOVY 30", "FOVY 30\nFOCAL 1e30"), "FOCAL", ["CAMERA: FOCAL must lie in [0, 1e+15]"]),
    ("aperture-huge", ("FOVY 30", "FOVY 30\nAPERTURE 1e20"), "APERTURE", ["[0, 1e+15]"]),
    ("scale-tiny", ("SCALE 1 1 1", "SCALE 1e-30 1 1"), "SCALE",
     ["OBJECT 0 frame 0: SCALE values each must be at least 1e-10", "found 1e-30 1 1"]),
    ("scale-huge", ("SCALE 1 1 1", "SCALE 1 1e20 1"), "SCALE", ["[-1e+15, 1e+15]"]),
    ("trans-beyond-float32", ("TRANS 0 0 0", "TRANS 0 4e38 0"), "TRANS", ["TRANS values each", "1e+15"]),
    ("rotat-beyond-float32", ("ROTAT 0 0 0", "ROTAT 0 0 3.5e38"), "ROTAT", ["float32's range"]),
    ("rgb-beyond-float32", ("RGB 1 1 1", "RGB 1 1 -1e39"), "RGB", ["float32's range"]),
    ("eye-huge", ("EYE 0 0 5", "EYE 0 0 1e16"), "EYE", ["CAMERA frame 0: EYE values each must lie"]),
    ("view-huge", ("VIEW 0 0 -1", "VIEW 0 0 -1e30"), "VIEW", ["[-1e+15, 1e+15]"]),
    ("specx-huge", ("RGB 1 1 1", "SPECX 1e12"), "SPECX", ["[0, 1e+09]", "SPECX 0 is a perfect mirror"]),
    ("specex-huge", ("RGB 1 1 1", "SPECEX 1e12"), "SPECEX", ["SPECEX must lie in [0, 1e+09]"]),
    ("ior-huge", ("RGB 1 1 1", "REFR 1\nREFRIOR 1e20"), "REFRIOR", ["1e+06"]),
    ("absorption-huge", ("RGB 1 1 1", "SCATTER 1\nABSCOEFF 1 1e31 1"), "ABSCOEFF", ["1e+30"]),
    ("iterations-beyond-int32", ("ITERATIONS 4", "ITERATIONS 2147483648"), "ITERATIONS",
     ["[1, 2147483647]", "32-bit"]),
    ("iterations-beyond-int64", ("ITERATIONS 4", "ITERATIONS 99999999999999999999"), "ITERATIONS",
     ["ITERATIONS must lie in"]),
]


def test_extreme_but_representable_values_still_parse():
    """The range checks leave every value that renders: bright small lights, big and small
    scenes, sharp lobes."""
    text = good().replace("RGB 1 1 1", "RGB 1 1 1\nEMITTANCE 1e29\nSPECX 1e7").replace(
        "SCALE 1 1 1", "SCALE 1e-9 1e14 -1e-9").replace("TRANS 0 0 0", "TRANS -1e14 0 1e-40").replace(
        "FOVY 30", "FOVY 30\nFOCAL 1e14\nAPERTURE 1e-30")
    desc = parse_scene(text, source="scene.txt")
    assert desc.materials[0].emittance == 1e29 and desc.camera.focus_distance == 1e14


@pytest.mark.parametrize("old_new, needle, words", [c[1:] for c in BAD_LINE_CASES],
                         ids=[c[0] for c in BAD_LINE_CASES])
def test_bad_line(old_new, needle, words):
    old, new = old_new
    base = good()
    assert old in base
    text = base.replace(old, new, 1)
    # the offending line is the last line holding ``needle`` in the replaced region
    start = base[: base.index(old)].count("\n") + 1
    region = range(start, start + new.count("\n") + 1)
    lines = text.split("\n")
    expected = [n for n in region if needle in lines[n - 1]][-1]
    assert_at(err_of(text), expected, *words)


def test_missing_material_message_matches_contract():
    mats = "\n".join(f"MATERIAL {i}\nRGB 1 1 1\n" for i in range(10))
    objs = "\n".join(OBJ.replace("OBJECT 0", f"OBJECT {i}") for i in range(3))
    bad = OBJ.replace("OBJECT 0", "OBJECT 3").replace("material 0", "material 12")
    text = "\n".join([mats, CAM, objs, bad])
    e = err_of(text)
    assert_at(e, line_of(text, "material 12"), "OBJECT 3 refers to MATERIAL 12, but only 0..9 exist")


def test_object_may_name_material_defined_later():
    d = parse_scene("\n".join([CAM, OBJ, MAT]))
    assert d.objects[0].material == 0


def test_no_materials_at_all():
    e = err_of("\n".join([CAM, OBJ]))
    assert_at(e, line_of("\n".join([CAM, OBJ]), "material 0"), "no MATERIAL")


def test_no_camera():
    text = "\n".join([MAT, OBJ])
    e = err_of(text)
    assert_at(e, len(text.rstrip("\n").split("\n")), "CAMERA")


def test_two_cameras():
    text = "\n".join([MAT, CAM, CAM, OBJ])
    e = err_of(text)
    assert_at(e, line_of(text, "CAMERA", 1), "second CAMERA", f"line {line_of(text, 'CAMERA')}")


@pytest.mark.parametrize("key", ["RES", "FOVY", "ITERATIONS", "FILE"])
def test_camera_missing_required(key):
    cam = "\n".join(s for s in CAM.split("\n") if not s.startswith(key + " "))
    text = "\n".join([MAT, cam, OBJ])
    assert_at(err_of(text), line_of(text, "CAMERA"), f"missing {key}")


@pytest.mark.parametrize("key", ["EYE", "VIEW", "UP"])
def test_camera_frame_missing_line(key):
    cam = "\n".join(s for s in CAM.split("\n") if not s.startswith(key + " "))
    text = "\n".join([MAT, cam, OBJ])
    assert_at(err_of(text), line_of(text, "frame 0"), f"missing {key}")


def test_camera_without_frames():
    cam = CAM.split("frame 0")[0]
    text = "\n".join([MAT, cam, OBJ])
    assert_at(err_of(text), line_of(text, "CAMERA"), "frame 0")


def test_object_without_type_or_material_or_frames():
    for drop, words in (("sphere", "missing the type"), ("material 0", "missing the 'material id'")):
        obj = "\n".join(s for s in OBJ.split("\n") if s != drop)
        text = "\n".join([MAT, CAM, obj])
        assert_at(err_of(text), line_of(text, "OBJECT 0"), words)
    obj = OBJ.split("frame 0")[0]
    text = "\n".join([MAT, CAM, obj])
    assert_at(err_of(text), line_of(text, "OBJECT 0"), "frame 0")


def test_line_before_any_block():
    text = "RGB 1 1 1\n\n" + good()
    assert_at(err_of(text), 1, "block header", "'RGB'")


def test_empty_file_and_comment_only_file(tmp_path):
    assert_at(err_of(""), 1, "empty")
    assert_at(err_of("\n  \n// only a comment\n"), 1, "empty")
    p = tmp_path / "empty.txt"
    p.write_bytes(b"")
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    assert str(ei.value).startswith(f"{p}:1: ") and "empty" in str(ei.value)


def test_binary_file(tmp_path):
    p = tmp_path / "bin.txt"
    p.write_bytes(b"MATERIAL 0\nRGB 1 1 1\n\x00\x01\x02garbage")
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    assert str(ei.value).startswith(f"{p}:3: ") and "binary" in str(ei.value)
    q = tmp_path / "latin1.txt"
    q.write_bytes(b"MATERIAL 0 // caf\xe9\nRGB 1 1 1\n")
    with pytest.raises(SceneError) as ei:
        load_scene(q)
    assert str(ei.value).startswith(f"{q}:1: ") and "UTF-8" in str(ei.value)
    e = err_of("MATERIAL 0\x00\n")
    assert_at(e, 1, "binary")


def test_nonexistent_and_directory(tmp_path):
    missing = tmp_path / "nope.txt"
    with pytest.raises(SceneError) as ei:
        load_scene(missing)
    assert str(ei.value).startswith(f"{missing}: ") and "no such" in str(ei.value)
    assert ei.value.file == str(missing) and ei.value.line is None
    with pytest.raises(SceneError) as ei:
        load_scene(tmp_path)
    assert str(ei.value).startswith(f"{tmp_path}: ") and "directory" in str(ei.value)


def test_unreadable_scene_file(tmp_path, monkeypatch):
    """A file that cannot be read (permission denied) is a SceneError naming the file. The
    read is made to fail by patching, so the test also runs as root (who can read anything)."""
    p = tmp_path / "locked.txt"
    p.write_text(good())

    def denied(self):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(type(p), "read_bytes", denied)
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    assert str(ei.value).startswith(f"{p}: ") and "Permission denied" in str(ei.value)


def test_mesh_is_a_directory_or_unreadable(tmp_path):
    (tmp_path / "dir.obj").mkdir()
    text = good().replace("sphere", "mesh dir.obj")
    assert_at(err_of(text, base_dir=tmp_path), line_of(text, "mesh dir.obj"), "directory")
    if os.geteuid() != 0:
        locked = tmp_path / "locked.obj"
        locked.write_text("v 0 0 0\n")
        locked.chmod(0)
        text = good().replace("sphere", "mesh locked.obj")
        assert_at(err_of(text, base_dir=tmp_path), line_of(text, "mesh locked.obj"), "cannot read")


def test_missing_mesh_in_file_reports_scene_path(tmp_path):
    text = good().replace("sphere", "mesh meshes/bunny.obj")
    p = tmp_path / "s.txt"
    p.write_text(text)
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    e = ei.value
    assert str(e).startswith(f"{p}:{line_of(text, 'mesh meshes')}: ")
    assert str(tmp_path / "meshes" / "bunny.obj") in str(e)


def test_error_is_a_value_error():
    assert issubclass(SceneError, ValueError)
    e = err_of("MATERIAL 0\nRGB a 1 1\n")
    assert e.reason.startswith("MATERIAL 0: RGB") and e.line == 2


def test_docs_example_parses():
    import re

    doc = ROOT / "docs" / "scene-format.md"
    if not doc.exists():
        pytest.skip("docs not present")
    example = re.search(r"```\n(// A white sphere.*?)```", doc.read_text(), re.S).group(1)
    d = parse_scene(example)
    assert len(d.materials) == 2 and len(d.objects) == 3


def test_former_camera_names_still_work_with_a_warning():
    """``CameraDesc.iterations`` and ``.focal`` (the file's ITERATIONS and FOCAL) are now
    ``spp`` and ``focus_distance``; the former names still construct, replace and read, each
    with a DeprecationWarning."""
    import dataclasses

    c = load_scene(SEED).camera
    with pytest.warns(DeprecationWarning, match="iterations= is deprecated; use spp="):
        c2 = dataclasses.replace(c, iterations=7)
    with pytest.warns(DeprecationWarning, match="focal= is deprecated; use focus_distance="):
        c3 = type(c)(c.width, c.height, c.fovy, 3, c.output, c.frames, focal=2.5)
    with pytest.warns(DeprecationWarning, match="CameraDesc.focal is deprecated"):
        assert (c2.spp, c3.spp, c3.focus_distance, c3.focal) == (7, 3, 2.5, 2.5)
    with pytest.warns(DeprecationWarning, match="CameraDesc.iterations is deprecated"):
        assert c2.iterations == 7
    with pytest.warns(DeprecationWarning, match="with_camera: iterations="):
        assert load_scene(SEED).with_camera(iterations=9).camera.spp == 9
