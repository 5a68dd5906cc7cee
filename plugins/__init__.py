"""Mitsuba plugins of si-mitsuba, registered on import.

Installed as ``si_mitsuba.plugins`` (see pyproject.toml). Each module
registers its plugins on its last line.
"""

import importlib as _importlib

# Modules are added here as they land; each registers itself on import.
_MODULES = ("samplers", "stochastic_iteration")

for _name in _MODULES:
    try:
        _importlib.import_module(f"{__name__}.{_name}")
    except ModuleNotFoundError as _e:  # not yet written
        if _e.name != f"{__name__}.{_name}":
            raise
