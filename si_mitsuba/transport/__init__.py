"""Light transport on patches by stochastic iteration (docs/design.md
sections 2 and 5). The map, low layers first; nothing imports a layer above
its own (tests/test_layers.py):

``lines.py``        the scene a transport holds (``SceneLink``), its extent
                    (``SceneExtent``: box, bundle sphere, ``eps``) and the line walk
``delta.py``        delta surfaces (mirrors, smooth and thin dielectrics, null): the walks through them
``environment.py``  the environment emitter's radiance along directions
``textures.py``     a material's textures as Mitsuba evaluates them, and their checks
``live.py``         the change watch of ``params.update()``
``media/``          a medium's volume elements and phase bins
``atlas/``          the patch atlas: geometry, the atlas, its build, the first shot
``operators/``      the random operators of one protocol, and how they are built
``iteration/``      the iteration and its mean, the start, the auto burn-in
``display/``        the displays (one object each) and the smooth interpolation
``gradients/``      the adjoint and tangent iterations
``settings.py``     the integrator's parameters, parsed once
``solve.py``        one scene's solve: what the integrator keeps, and its life cycle
"""

from ..errors import AtlasError, MediaError, TransportError  # noqa: F401
from .atlas.build import build_atlas  # noqa: F401
from .atlas.patches import PatchAtlas  # noqa: F401
from .iteration.stochastic import StochasticIteration  # noqa: F401
from .operators.build import STRATEGIES, Transport, make_operator, make_transport  # noqa: F401
from .operators.combined import Combined  # noqa: F401
from .operators.directions import RandomDirections  # noqa: F401
from .operators.protocol import TransportOperator  # noqa: F401
from .operators.shooting import Shooting  # noqa: F401
from .solve import Solve  # noqa: F401
