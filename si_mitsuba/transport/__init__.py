"""Light transport on patches: the patch atlas (atlas.py), first-shot
emission of delta emitters (first_shot.py), the random transport operators
and the iteration."""

from .atlas import AtlasError, PatchAtlas, build_atlas  # noqa: F401
from .directions import RandomDirections  # noqa: F401,E402
from .iteration import StochasticIteration  # noqa: F401,E402
from .shooting import Shooting  # noqa: F401,E402
from .combined import Combined  # noqa: F401,E402
from .strategies import STRATEGIES, make_operator  # noqa: F401,E402
