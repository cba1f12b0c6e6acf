"""mgslam: monocular Gaussian SLAM with language-extended loop closure."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from mgslam.interrupts import defer_early
from mgslam.simd import pin_avx2

__version__ = "0.1.0"

# the mgslam command: Ctrl-C while its libraries load is kept for main() (one line, exit 130)
defer_early()

# before numpy, OpenBLAS and OpenCV load: the same kernels on every x86-64 CPU (mgslam/simd.py)
pin_avx2()


def _checkout_factors() -> None:
    """Serve ``mgslam.factors`` from the checkout's ``factors/`` where no install maps it.

    pyproject.toml installs the top-level ``factors/`` folder as ``mgslam.factors`` (wheels and
    editable installs alike); a checkout on ``sys.path``, or an editable install made before that
    mapping, cannot import it, so the folder beside this package is loaded under that name.
    """
    if importlib.util.find_spec(f"{__name__}.factors") is not None:
        return
    folder = Path(__file__).resolve().parents[1] / "factors"
    spec = importlib.util.spec_from_file_location(
        f"{__name__}.factors", folder / "__init__.py", submodule_search_locations=[str(folder)]
    )
    if spec is None or spec.loader is None or not (folder / "__init__.py").is_file():
        return
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)


_checkout_factors()
