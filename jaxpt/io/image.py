"""Image files: linear float32 RGB arrays to and from ``.exr`` (linear) and ``.png`` (8-bit sRGB).

Host-side only (numpy, OpenEXR, colour-science with its imageio backend); never imports JAX.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

__all__ = ["output_path", "read_image", "unwritable_reason", "write_image"]

_EXR = ".exr"
_PNG = ".png"


def output_path(name: str | os.PathLike, frame: int | None = None) -> tuple[Path, str | None]:
    """The path that :func:`write_image` really writes for ``name``, and a warning if it differs.

    ``.exr`` and ``.png`` (any case) are written as given; any other extension (the legacy
    ``.bmp``) or none becomes ``.png`` beside it, with the same stem. With ``frame`` given,
    ``name.ext`` becomes ``name.FRAME.ext`` (the contract's naming when rendering all frames).

    Returns:
        ``(path, warning)``; ``warning`` is ``None`` when the path is the one asked for.
    """
    p = Path(name)
    warning = None
    if p.suffix.lower() not in (_EXR, _PNG):
        q = p.with_suffix(_PNG) if p.suffix else p.with_name(p.name + _PNG)
        what = f"extension {p.suffix!r}" if p.suffix else "no extension"
        warning = (f"image file {str(p)!r} has {what}; only .exr and .png are written: "
                   f"writing 8-bit sRGB PNG {str(q)!r} instead")
        p = q
    if frame is not None:
        p = p.with_name(f"{p.stem}.{int(frame)}{p.suffix}")
    return p, warning


def _check_image(img) -> np.ndarray:
    arr = np.asarray(img)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"expected an image of shape (H, W, 3), found shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"expected a real-valued image, found dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _write_exr(path: str, img: np.ndarray) -> None:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": img}).write(path)


def import_colour():
    """colour-science, imported without its warning that matplotlib (an optional extra of
    ours, needed only for plots) is missing."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Matplotlib.*not available")
        import colour
    return colour


def _write_png(path: str, img: np.ndarray) -> None:
    colour = import_colour()

    img = np.where(np.isfinite(img), img, 0.0)
    enc = colour.cctf_encoding(np.clip(img, 0.0, 1.0), function="sRGB")
    colour.io.write_image(enc, path, bit_depth="uint8", method="Imageio")


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_image(path: str | os.PathLike, img) -> Path:
    """Write a linear RGB image atomically; return the path really written.

    Args:
        path: the output file. ``.exr``: linear float32 RGB, ZIP compressed. ``.png``: 8-bit
            sRGB, values clipped to [0, 1], non-finite pixels written as 0. Any other extension
            is written as ``.png`` beside it, with a :class:`UserWarning` (see :func:`output_path`).
        img: array-like of shape (H, W, 3), linear radiance.

    Returns:
        The :class:`~pathlib.Path` written.

    The image goes to a temporary file in the same directory, which then replaces the target
    with ``os.replace``: a failed write leaves an existing file as it was and no temporary behind.
    """
    arr = _check_image(img)
    final, warning = output_path(path)
    if warning:
        warnings.warn(warning, UserWarning, stacklevel=2)
    writer = _write_exr if final.suffix.lower() == _EXR else _write_png
    parent = final.parent
    parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{final.stem}.", suffix=f".tmp{final.suffix}")
    os.close(fd)
    try:
        writer(tmp, arr)
        mode = final.stat().st_mode & 0o777 if final.exists() else 0o666 & ~_umask()
        os.chmod(tmp, mode)
        os.replace(tmp, final)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return final


def unwritable_reason(path: str | os.PathLike) -> str | None:
    """Why :func:`write_image` could not write ``path`` (the file it would really write), or
    ``None`` when it can, as far as can be told before writing: the directory, or the nearest
    one above it that exists (``write_image`` creates the rest), must be a directory in which a
    file can be created. Creating one is the test (the permission bits do not tell for root or
    for a read-only file system); it is removed at once."""
    final, _ = output_path(path)
    final = Path(os.path.abspath(final))
    if final.is_dir():
        return f"{str(final)!r} is a directory"
    probe = final.parent
    while not probe.exists() and not probe.is_symlink() and probe.parent != probe:
        probe = probe.parent
    if not probe.is_dir():
        return f"cannot create the directory {str(final.parent)!r}: {str(probe)!r} is not a directory"
    try:
        fd, tmp = tempfile.mkstemp(dir=probe, prefix=".jaxpt-probe.")
    except OSError as e:
        return f"cannot write into the directory {str(probe)!r} ({e.strerror or e})"
    os.close(fd)
    try:
        os.unlink(tmp)
    except OSError:
        pass
    return _writer_missing(final)


def _writer_missing(final: Path) -> str | None:
    """Why the library that writes ``final``'s format cannot be imported, or ``None``."""
    try:
        if final.suffix.lower() == _EXR:
            import OpenEXR  # noqa: F401
        else:
            import_colour()
    except ImportError as e:
        return f"the {final.suffix or '.png'} writer needs a module that does not import ({e})"
    return None


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = {name: np.asarray(c.pixels) for name, c in f.channels().items()}
    if all(k in ch for k in "RGB"):
        planes = [ch["R"], ch["G"], ch["B"]]
    elif "Y" in ch:
        planes = [ch["Y"]] * 3
    else:
        # Layered names such as "beauty.R": take the first layer with all three.
        for k in sorted(ch):
            if k.endswith(".R"):
                stem = k[:-2]
                if f"{stem}.G" in ch and f"{stem}.B" in ch:
                    planes = [ch[f"{stem}.R"], ch[f"{stem}.G"], ch[f"{stem}.B"]]
                    break
        else:
            raise ValueError(f"{path}: expected R, G and B (or Y) channels, found {sorted(ch)}")
    return np.stack(planes, axis=-1).astype(np.float32)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as linear RGB.

    ``.exr`` is read as stored (RGB, separate R/G/B or Y channels; half or float). Other
    formats (``.png``, 8 or 16 bit) are taken as sRGB-encoded and decoded; alpha is dropped.
    ``.npy`` is a linear (H, W, 3) array as ``numpy.save`` wrote it (needs no image library).

    Returns:
        float32 array of shape (H, W, 3).
    """
    p = Path(path)
    if p.suffix.lower() == _EXR:
        return _read_exr(p)
    if p.suffix.lower() == ".npy":
        arr = np.load(p, allow_pickle=False)
        if arr.ndim != 3 or arr.shape[2] < 3:
            raise ValueError(f"{p}: expected an (H, W, 3) array, got shape {arr.shape}")
        return np.ascontiguousarray(arr[..., :3], dtype=np.float32)
    import imageio.v3 as iio

    colour = import_colour()

    # imageio directly: colour.io.read_image squeezes away a height or width of 1.
    raw = np.asarray(iio.imread(p))
    if np.issubdtype(raw.dtype, np.integer):
        img = raw.astype(np.float32) / np.float32(np.iinfo(raw.dtype).max)
    else:
        img = raw.astype(np.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[2] >= 3:
        img = img[..., :3]
    else:  # grey, or grey + alpha
        img = np.repeat(img[..., :1], 3, axis=2)
    return np.asarray(colour.cctf_decoding(img, function="sRGB"), dtype=np.float32)
