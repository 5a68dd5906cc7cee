"""The optimisation pace: the patch budget, the lines of a step and the
steps of a render and of a derivative pass chosen for an optimisation, the
pace rule's sibling (docs/design.md section 5.13, "The optimisation pace").

A solve is an optimisation's when the scene has a parameter with gradients
enabled (:func:`gradients_enabled`) as it is built, or when one first gets
them (a later ``params.update(opt)``). The rule then fills the settings the
user left unset (``None``); whatever the user set is kept.

**The model.** Near its optimum an optimiser's step is limited by the
noise of the gradient, and the gradient of an image loss is noisy for two
reasons: the image's pixel samples (``prb`` has the same noise), and the
patch solution the display reads (its indirect light), which is the mean
of the render's primal steps; the adjoint's noise and the gradient chain's
multiply a loss gradient that is itself noise near the optimum, so they
come second. With ``S = pixels x spp`` camera samples and ``Lambda``
primal lines per optimiser step the variance is about ``a / S + b /
Lambda`` and the cost ``c S + d Lambda`` (the display against the walk);
the product, the cost of a given error, is least at ``Lambda = k S``,
``k = sqrt(b c / (a d))``: the lines in proportion to the camera samples. ``k`` is a ratio of the scene's noise and
cost constants, measured on the Cornell box (the README gives the
numbers): :data:`LINES_PER_SAMPLE`. The rule:

* ``line_budget`` (lines per step): :data:`LINES_PER_SAMPLE` times the
  film's pixels (the largest film of the scene's sensors), clamped to
  ``[LINE_BUDGET_MIN, DEFAULT_LINE_BUDGET]`` (below the floor a step's fixed
  kernels cost more than its lines); the pace rule then picks the bundle
  resolution from the patch size and fills this budget with directions;
* ``render_steps`` (a render's primal steps, taken by the round's first
  view and shared by the round's other views):
  ``max(1, round(LINES_PER_SAMPLE x pixels x spp / line_budget))`` for the
  render's own film and samples per pixel, so that ``Lambda = k S`` for one
  view, whatever the number of views (below, "Views");
* ``adjoint_steps``: ``max(1, ceil(ADJOINT_SHARE x render_steps))`` of the
  round (its noise comes second, above);
* ``patches``: the film's pixels over :data:`PIXELS_PER_PATCH`, clamped to
  ``[PATCHES_MIN, DEFAULT_PATCHES]``: the noise of a gradient summed over
  many patches does not depend on their number (a patch's variance grows
  with the count as its weight falls), so the count is a matter of cost
  (the materials are refreshed and differentiated on every patch every
  optimiser step) and of the discretisation the display shows, which an
  image of that many pixels cannot resolve much finer.

A view without a camera (a surface objective) takes :data:`SURFACE_STEPS`
primal steps when it begins a round.

**Views.** With K views of one scene the loss sums K images: their pixel
noise falls as ``1 / K``, and the model would scale ``Lambda`` with ``K
S``. But the views read one patch solution, whose error moves every
view's gradient alike, and Adam's momentum averages it over the
iterations, since each iteration's primal lines are new: measured on the
inverse study's walls (quick scale, 1 spp a view, ``render_views``), the
steps of one view shared by the K views reached 2 % parameter error
sooner *and* at a lower cost than K times as many (8 views: step 107
after 7.2 s against step 106 after 13.2 s, ``prb`` 26.2 s; 16 views:
10.3 s against 19.2 s, ``prb`` 84.7 s; the README's race). So a round's
steps are one view's.

What it leaves out: the constants are the Cornell box's; the model holds
near the optimum (far from it any gradient of the right sign serves);
``spp`` is the render's, so a render at more samples per pixel takes more
steps; the rule does not go back to the plain defaults when gradients are
disabled again (make a new integrator for a reference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..operators.build import DEFAULT_PATCHES
from ..operators.directions import DEFAULT_LINE_BUDGET

LINES_PER_SAMPLE = 8
"""``k``: primal lines per camera sample of a render (module docstring)."""

LINE_BUDGET_MIN = 6 * 64 * 64
"""The fewest lines per step the rule gives (a step's fixed kernels cost about
as much as this many lines' walk)."""

PIXELS_PER_PATCH = 2
"""Film pixels per patch of the rule's patch budget."""

PATCHES_MIN = 1024
"""The fewest patches the rule gives."""

ADJOINT_SHARE = 0.5
"""Adjoint steps per primal step of the round."""

SURFACE_STEPS = 2
"""Primal steps of a round begun by a view without a camera (a surface objective)."""


def film_pixels(scene: mi.Scene) -> int:
    """The pixels of the largest film of ``scene``'s sensors (its crop), 0 without a sensor."""
    pixels = 0
    for sensor in scene.sensors():
        size = sensor.film().crop_size()
        pixels = max(pixels, int(size[0]) * int(size[1]))
    return pixels


def gradients_enabled(scene: mi.Scene) -> bool:
    """Whether a parameter of ``scene`` (``mi.traverse``; the integrators'
    own left out) has gradients enabled, also inside ``dr.suspend_grad()``
    (``mi.render`` renders under it)."""
    params = mi.traverse(scene)
    with dr.resume_grad():
        for value, value_type, node, _ in params.properties.values():
            if isinstance(node, mi.Integrator):
                continue
            if value_type is not None:
                value = params.get_property(value, value_type, node)
            if value is not None and (dr.is_array_v(value) or dr.is_struct_v(value)) and dr.grad_enabled(value):
                return True
    return False


@dataclass(frozen=True)
class OptimisationPace:
    """The rule's values for a scene whose film has ``pixels`` pixels (module docstring)."""

    pixels: int

    @classmethod
    def of(cls, scene: mi.Scene) -> OptimisationPace | None:
        """The pace of ``scene`` when it has a parameter with gradients enabled, else None."""
        return cls(film_pixels(scene)) if gradients_enabled(scene) else None

    @property
    def patches(self) -> int:
        return int(min(max(self.pixels // PIXELS_PER_PATCH, PATCHES_MIN), DEFAULT_PATCHES))

    @property
    def line_budget(self) -> int:
        return int(min(max(LINES_PER_SAMPLE * self.pixels, LINE_BUDGET_MIN), DEFAULT_LINE_BUDGET))

    def render_steps(self, pixels: int, spp: int, line_budget: int) -> int:
        """The primal steps of a round whose view has ``pixels`` pixels at
        ``spp`` samples per pixel, ``line_budget`` lines a step (the solve's)."""
        return max(1, int(round(LINES_PER_SAMPLE * int(pixels) * int(spp) / max(int(line_budget), 1))))

    @staticmethod
    def adjoint_steps(render_steps: int) -> int:
        """The adjoint steps of a derivative pass of a round of ``render_steps`` primal steps."""
        return max(1, math.ceil(ADJOINT_SHARE * int(render_steps)))

    def as_dict(self) -> dict:
        return {"pixels": self.pixels, "patches": self.patches, "line_budget": self.line_budget}
