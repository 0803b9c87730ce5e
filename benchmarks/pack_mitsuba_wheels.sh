#!/usr/bin/env bash
# Pack Mitsuba 3 (and the other packages the benchmarks import) for the GPU machine, which has
# Python 3.12 and no network, into .whl/ (ignored by git), under the device tool's 64 MiB limit.
#
#   bash benchmarks/pack_mitsuba_wheels.sh        # then carry ".whl" (and ".refs") in the device call
#
# The mitsuba wheel (62 MB) holds every variant; only cuda_ad_rgb, llvm_ad_rgb and scalar_rgb (with
# the mitsuba_alias and mitsuba_ext modules every variant imports) and
# the plugins the translated scenes use are kept, re-packed as one .tar.xz (29 MB) that
# benchmarks/gpu_session.sh unpacks into /tmp/site.
set -eu
dl() {
    python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d "$1" "$2"
}
tmp=$(mktemp -d)
dl "$tmp" mitsuba==3.9.1
dl "$tmp" drjit==1.5.0
mkdir -p .whl "$tmp/site"
(cd "$tmp/site" && for w in "$tmp"/mitsuba-*.whl "$tmp"/drjit-*.whl; do unzip -q -o "$w"; done)
m="$tmp/site/mitsuba"
ls "$m"/*.cpython-312-*.so | grep -v -E '/(cuda_ad_rgb|llvm_ad_rgb|scalar_rgb|mitsuba_alias|mitsuba_ext)\.' | xargs rm -f
(cd "$m/plugins" && rm -f ellipsoids*.so volpathmis.so bsplinecurve.so sdfgrid.so sunsky.so \
    timed_sunsky.so ptracer.so cylinder.so principled*.so linearcurve.so blendbsdf_polarized.so \
    hair.so measured*.so pplastic.so polarizer.so retarder.so stokes.so)
tar -C "$tmp/site" -cJf .whl/mitsuba-cp312-trim.tar.xz .
dl .whl colour-science==0.4.7
dl .whl openexr==3.5.3
dl .whl tqdm==4.70.1
rm -rf "$tmp"
du -sh .whl
