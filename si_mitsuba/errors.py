"""The error hierarchy of si-mitsuba: one root, one class per layer.

Every error the package raises on purpose derives from
:class:`SiMitsubaError`, so a caller can catch the package's refusals
apart from bugs. The layer classes also derive from the built-in type a
caller would expect (``ValueError`` for bad input, ``MemoryError`` for a
size that does not fit), so ``except ValueError`` keeps working.

Messages say what is wrong and where: the parameter, the file, the shape.
The layers' own modules re-export their class (``GeneratorError`` from
``si_mitsuba.generators``, ``AtlasError`` from ``si_mitsuba.transport``,
...), so this module imports nothing of the package and no import circle
can pass through it.
"""

from __future__ import annotations


class SiMitsubaError(Exception):
    """The root of every error si-mitsuba raises on purpose."""


class ParameterError(SiMitsubaError, ValueError):
    """A bad parameter value: the message names the parameter and the rule."""


class ResourceError(SiMitsubaError, MemoryError):
    """A size that would not fit in memory, refused before allocating: the
    message gives the estimate, the limit and the parameter to lower."""


class GeneratorError(ParameterError):
    """A bad argument to a generator or to a sampler built on one."""


class TransportError(SiMitsubaError, ValueError):
    """A scene the transport cannot handle (patches, media, operators)."""


class AtlasError(TransportError):
    """A scene, shape or material the patch atlas cannot cut into patches."""


class MediaError(TransportError):
    """A participating medium the volume elements cannot represent."""


class StudyError(SiMitsubaError, ValueError):
    """A study, its pieces, references or state files."""


class StateError(StudyError):
    """A state file that does not fit the integrator or scene, or is damaged."""


class StiffnessWarning(SiMitsubaError, UserWarning):
    """A scene and strategy whose estimates are known to be heavy-tailed
    (shooting in a nearly closed, highly reflective scene): the run goes
    on, but its mean may be far off without looking noisy. The message
    gives the measured contraction and the strategy to use instead."""
