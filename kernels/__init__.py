"""Warp kernels and `@wp.func`s of dpdem-warp, grouped by physics.

Installed as ``dpdem_warp.kernels`` (setuptools ``package-dir``); always import it by that name so
that Warp compiles each module once. All geometry and state are float64 (SPEC §7: bond strains and
contact overlaps are differences of nearly equal positions).
"""
import warp as wp

wp.config.quiet = True
wp.set_module_options({"enable_backward": False})
