"""Render a jaxpt scene with Mitsuba 3 and measure its convergence like ``jaxpt converge``.

    pip install mitsuba          # optional, for this benchmark only (not a jaxpt dependency)
    python examples/compare_mitsuba.py scenes/cornell.txt --resolution 200x200 \\
        --reference REF.exr --spp 1,2,4,8,16,32,64 [--json] [--plot out.png --overlay jaxpt.json ...]

The translation and the measurement live in ``jaxpt.tools.peer_mitsuba`` (see its docstring).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxpt.tools.peer_mitsuba import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
