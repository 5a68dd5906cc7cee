"""Light transport on patches: the patch atlas (atlas.py, built by
atlas_build.py), first-shot emission of delta emitters (first_shot.py), the
volume elements of a medium (volume.py, phase.py), the random transport
operators of one protocol (operator.py: directions.py, shooting.py,
combined.py, media.py), how they are built (strategies.py), the iteration
(iteration.py) and the display (display.py)."""

from ..errors import AtlasError, MediaError, TransportError  # noqa: F401
from .atlas import PatchAtlas  # noqa: F401
from .atlas_build import build_atlas  # noqa: F401
from .combined import Combined  # noqa: F401
from .directions import RandomDirections  # noqa: F401
from .iteration import StochasticIteration  # noqa: F401
from .operator import TransportOperator  # noqa: F401
from .shooting import Shooting  # noqa: F401
from .strategies import STRATEGIES, Transport, make_operator, make_transport  # noqa: F401
