"""Image files: EXR round trip, PNG sRGB encoding, legacy extensions, atomic writes."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from jaxpt.io import image
from jaxpt.io.image import output_path, read_image, write_image

REF_EXR = Path("/work/shared/refs/sampleScene.ref.exr")
if not REF_EXR.exists():
    REF_EXR = Path(__file__).resolve().parents[2] / "shared" / "refs" / "sampleScene.ref.exr"


def srgb(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)


def srgb_inv(v):
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def no_temp_files(d: Path) -> bool:
    return not [p for p in d.iterdir() if ".tmp" in p.name]


def test_exr_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    img = (rng.random((7, 11, 3)) * 10).astype(np.float32)
    img[0, 0] = [0.0, 1e-30, 65504.0 * 4]  # beyond half range: stored as float
    out = write_image(tmp_path / "a.exr", img)
    assert out == tmp_path / "a.exr" and out.exists()
    back = read_image(out)
    assert back.dtype == np.float32 and back.shape == (7, 11, 3)
    np.testing.assert_array_equal(back, img)
    assert no_temp_files(tmp_path)


def test_exr_accepts_float64_and_lists(tmp_path):
    img = np.full((2, 3, 3), 0.1, dtype=np.float64)
    back = read_image(write_image(tmp_path / "b.exr", img))
    np.testing.assert_array_equal(back, img.astype(np.float32))


def test_exr_separate_channels_and_half(tmp_path):
    rng = np.random.default_rng(1)
    r, g, b = (rng.random((4, 5)).astype(np.float16) for _ in range(3))
    p = tmp_path / "sep.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"R": r, "G": g, "B": b}).write(str(p))
    back = read_image(p)
    assert back.dtype == np.float32 and back.shape == (4, 5, 3)
    np.testing.assert_array_equal(back, np.stack([r, g, b], -1).astype(np.float32))

    y = rng.random((3, 2)).astype(np.float32)
    q = tmp_path / "grey.exr"
    OpenEXR.File({"type": OpenEXR.scanlineimage}, {"Y": y}).write(str(q))
    np.testing.assert_array_equal(read_image(q), np.stack([y] * 3, -1))


def test_reads_reference_exr():
    """An EXR written by another program (Mitsuba's reference, in ../shared/refs): shape, dtype,
    and the mean its README states."""
    ref = read_image(REF_EXR)
    assert ref.shape == (800, 800, 3) and ref.dtype == np.float32
    np.testing.assert_allclose(ref.reshape(-1, 3).mean(0), [1.133, 1.066, 0.891], atol=2e-3)


def test_png_follows_srgb_curve(tmp_path):
    x = np.linspace(0.0, 1.0, 256, dtype=np.float32)
    vals = np.concatenate([x, [0.0031308, 0.002, 0.5, 0.18, 0.214, 1.0]]).astype(np.float32)
    img = np.stack([vals, vals[::-1], np.full_like(vals, 0.18)], -1)[None]
    out = write_image(tmp_path / "c.png", img)
    assert out == tmp_path / "c.png"
    import imageio.v3 as iio

    raw = iio.imread(out)
    assert raw.dtype == np.uint8 and raw.shape == (1, vals.size, 3)
    expected = srgb(img[0]) * 255
    assert np.max(np.abs(raw.astype(np.float64) - expected)) <= 1.0
    # mid grey 0.18 -> about 118
    assert abs(int(raw[0, 0, 2]) - 118) <= 1
    back = read_image(out)
    assert back.dtype == np.float32 and back.shape == img.shape
    np.testing.assert_allclose(back, srgb_inv(raw / 255.0), atol=1e-6)
    # linear read-back matches the input within one 8-bit code
    code_err = np.abs(srgb(back) - srgb(img))
    assert code_err.max() <= 1 / 255 + 1e-6


def test_png_clips_and_zeroes_non_finite(tmp_path):
    img = np.array([[[np.nan, np.inf, -np.inf], [2.0, -1.0, 0.5]]], dtype=np.float32)
    import imageio.v3 as iio

    raw = iio.imread(write_image(tmp_path / "d.png", img))
    assert raw[0, 0].tolist() == [0, 0, 0]
    assert raw[0, 1].tolist()[:2] == [255, 0]


def test_legacy_extension_becomes_png_with_warning(tmp_path):
    img = np.full((3, 4, 3), 0.5, dtype=np.float32)
    with pytest.warns(UserWarning, match=r"test\.png"):
        out = write_image(tmp_path / "test.bmp", img)
    assert out == tmp_path / "test.png" and out.exists()
    assert not (tmp_path / "test.bmp").exists()
    assert read_image(out).shape == (3, 4, 3)
    with pytest.warns(UserWarning):
        assert write_image(tmp_path / "noext", img) == tmp_path / "noext.png"


def test_output_path():
    assert output_path("a/b.exr") == (Path("a/b.exr"), None)
    assert output_path("B.PNG") == (Path("B.PNG"), None)
    p, w = output_path("test.bmp")
    assert p == Path("test.png") and "test.png" in w and ".bmp" in w
    assert output_path("x.exr", frame=2) == (Path("x.2.exr"), None)
    p, w = output_path("dir/test.bmp", frame=0)
    assert p == Path("dir/test.0.png") and w


def test_no_warning_for_exr_and_png(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_image(tmp_path / "e.exr", np.zeros((1, 1, 3)))
        write_image(tmp_path / "e.png", np.zeros((1, 1, 3)))


@pytest.mark.parametrize("name", ["keep.exr", "keep.png"])
@pytest.mark.parametrize("bad", [np.zeros((4, 4)), np.zeros((4, 4, 4)), np.zeros((0, 4, 3)),
                                 np.zeros((4, 4, 3), dtype=complex)], ids=["2d", "rgba", "empty", "complex"])
def test_failed_write_leaves_existing_file(tmp_path, name, bad):
    good = np.full((2, 2, 3), 0.25, dtype=np.float32)
    target = write_image(tmp_path / name, good)
    before = target.read_bytes()
    with pytest.raises(ValueError, match="expected"):
        write_image(target, bad)
    assert target.read_bytes() == before
    assert no_temp_files(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_writer_crash_mid_write_is_atomic(tmp_path, monkeypatch):
    target = write_image(tmp_path / "f.exr", np.ones((2, 2, 3)))
    before = target.read_bytes()

    def broken(path, img):
        Path(path).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(image, "_write_exr", broken)
    with pytest.raises(OSError, match="disk full"):
        write_image(target, np.zeros((2, 2, 3)))
    assert target.read_bytes() == before
    assert no_temp_files(tmp_path)


def test_replaces_existing_file_and_permissions(tmp_path):
    t = tmp_path / "g.png"
    write_image(t, np.zeros((2, 2, 3)))
    write_image(t, np.ones((2, 2, 3)))
    np.testing.assert_allclose(read_image(t), 1.0)
    # a new file gets the usual 0o666 & ~umask (not mkstemp's 0o600); a replaced one keeps its mode
    umask = os.umask(0)
    os.umask(umask)
    assert t.stat().st_mode & 0o777 == 0o666 & ~umask
    os.chmod(t, 0o640)
    write_image(t, np.zeros((2, 2, 3)))
    assert t.stat().st_mode & 0o777 == 0o640
    assert no_temp_files(tmp_path)


def test_creates_missing_directory(tmp_path):
    out = write_image(tmp_path / "new" / "dir" / "h.exr", np.zeros((1, 2, 3)))
    assert out.exists()


def test_colour_imports_without_the_matplotlib_warning():
    """colour-science warns at import when matplotlib (our optional ``plot`` extra) is missing;
    jaxpt imports it with that warning silenced, so a render prints no such noise. Run in a
    fresh interpreter with every warning an error."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-W", "error", "-c",
                        "from jaxpt.io.image import import_colour; import_colour().cctf_encoding(0.5)"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "Matplotlib" not in r.stderr
