"""dpdem-warp: bonded dilated-polyhedral DEM of sea ice in NVIDIA Warp (CPU and CUDA).

The Warp kernels live in the top-level ``kernels/`` folder and are installed as
``dpdem_warp.kernels``. When this package is imported straight from a source checkout (the repo
root on ``sys.path``, e.g. ``python -m pytest`` there), the checkout's ``kernels/`` is mapped to
the same name, so the kernels are always one module, compiled once.
"""
import os as _os

_root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if not _os.path.isdir(_os.path.join(__path__[0], "kernels")) and _os.path.isfile(
        _os.path.join(_root, "kernels", "__init__.py")) and _os.path.isfile(_os.path.join(_root, "pyproject.toml")):
    __path__.append(_root)
