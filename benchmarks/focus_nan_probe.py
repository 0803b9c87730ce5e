"""Non-finite values of the focus derivative on a thin-lens box (FOCAL 13, APERTURE 0.4, tent
filter, 256x256, 2 keys x 16 spp), naive and exact: the reproduction of a report of NaNs in the
naive derivative (not reproduced on the CPU at smaller sizes).

    PYTHONPATH=. python benchmarks/focus_nan_probe.py [--resolution 256] [--out probe.json]

Prints and writes JSON: per method, the count of non-finite derivative and image values.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
os.environ.setdefault("JAXPT_TEST_CODEGEN", "default")  # no CPU codegen flag from the test set-up

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from conftest import box_scene  # noqa: E402
from jaxpt import build_scene, parameters, parse_scene, render, replace_parameters  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", "--res", dest="res", type=int, default=256,
                    help="image width and height (default 256; also written --res)")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--out", help="JSON file to write")
    args = ap.parse_args(argv)
    sc = build_scene(parse_scene(box_scene(res=(args.res, args.res), depth=8,
                                           camera_extra="FOCAL 13\nAPERTURE 0.4\n")))
    f0 = parameters(sc)["camera.focus_distance"]
    out = {"resolution": args.res, "spp": args.spp, "device": jax.devices()[0].device_kind}
    for method in ("naive", "exact"):
        bad_d = bad_img = 0
        for key in (0, 1):
            def f(x, key=key, method=method):
                return render(replace_parameters(sc, {"camera.focus_distance": x}), spp=args.spp, key=key,
                              filter="tent", gradient=method)
            img, d = jax.jvp(f, (f0,), (jnp.ones_like(f0),))
            bad_d += int(jnp.sum(~jnp.isfinite(d)))
            bad_img += int(jnp.sum(~jnp.isfinite(img)))
        out[method] = {"nonfinite_derivative": bad_d, "nonfinite_image": bad_img}
    print(json.dumps(out, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
