"""si-mitsuba: stochastic iteration for light transport in Mitsuba 3.

Importing the package picks a libLLVM and the Mitsuba variant
(``SI_MITSUBA_VARIANT`` if set, else ``cuda_ad_rgb`` where CUDA works, else
``llvm_ad_rgb``) and registers every plugin of ``si_mitsuba.plugins``: the
samplers named after the generators and the ``stochastic_iteration``
integrator.
"""

from ._environment import configure_libllvm as _configure_libllvm

_llvm_path = _configure_libllvm()

import mitsuba as mi  # noqa: E402  (after DRJIT_LIBLLVM_PATH is set)

from ._environment import choose_variant as _choose_variant  # noqa: E402

variant = _choose_variant(_llvm_path)
if mi.variant() != variant:
    mi.set_variant(variant)

from . import (
    generators,  # noqa: E402,F401
    plugins,  # noqa: E402,F401  (registers the Mitsuba plugins)
    scalar,  # noqa: E402,F401
)
from .transport.gradients.surface import SurfaceRadiance, surface_radiance  # noqa: E402,F401
from .transport.gradients.views import render_views  # noqa: E402,F401

__version__ = "0.1.0"
