"""Correctness across pool sizes on the present device: the seed scene at 200x200 against the
box-downsampled Mitsuba reference (image mean and relMSE), for several pool sizes."""

import sys


from jaxpt.build import build_scene
from jaxpt.bundled import bundled_scene
from jaxpt.converge import load_reference
from jaxpt.metrics import relmse
from jaxpt.integrator.passes import device_kind
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import load_scene

ref, _ = load_reference(sys.argv[1], 200, 200)
desc = load_scene(bundled_scene())
desc = desc.with_camera(width=200, height=200)
sc = build_scene(desc)
print("device", device_kind(), "ref mean", ref.mean(axis=(0, 1)))
for pool in (4096, 262144, 1 << 20):
    s = RenderSession(sc, spp=64, key=1, pool_size=pool)
    for _ in s.passes():
        pass
    img = s.image()
    print(f"pool={pool} mean={img.mean(axis=(0, 1))} relmse={relmse(img, ref):.4f} "
          f"seg/sample={s.segments / (200 * 200 * 64):.3f}", flush=True)
