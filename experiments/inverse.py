"""Study: inverse rendering of the Cornell box (scenes/cornell_box.xml) in
two cases, each from a ``path``-traced target image, with ``mi.ad.Adam``,
once through ``stochastic_iteration``'s gradients (the adjoint iteration,
:mod:`si_mitsuba.transport.gradients.adjoint`) and once through Mitsuba's ``prb``,
from the same starting guess (every unknown grey 0.5), with the same loss
(the image MSE), learning-rate schedule, image size and samples per pixel:

* ``walls``: the three wall colours, the diffuse reflectances of the BSDFs
  ``red``, ``green`` and ``white`` (``white`` is also the light's, the
  floor's, the ceiling's, the back wall's and the boxes'): 9 numbers;
* ``texture``: the back wall (shape ``back``) given its own diffuse BSDF
  with a 4 x 4 ``bitmap`` reflectance of 16 distinct colours
  (:data:`TEXTURE`, nearest filtering: each texel one unknown colour), the
  two boxes left out (they hide parts of five texels), the rest of the
  scene as in the file and known: 48 numbers. The scene is built here
  (:func:`textured_scene`); the file stays as it is. Its patch budgets are
  chosen so that the back wall's sub-triangles tile the texel grid (each
  patch inside one texel, :func:`back_wall_cells`), so that every patch's
  average of the texture is one texel's colour.

Measured, per run and optimiser step: the parameter error (relative L1 of
the recovered numbers against the scene's own), the image loss, and the
wall time (each step closed by ``dr.sync_thread()`` before the clock is
read; the first step, JIT compilation and the atlas build, is timed apart).
The time from which each run's parameter error reaches :data:`THRESHOLD`
and stays below it to the run's end gives the ratio of the finding.
Stochastic iteration runs with its default display (``nee``: direct light
by next-event estimation, indirect light from the patches) at each scale's
patch budgets, and in the ``walls`` case once with the piecewise-constant
display (``patch``), at the first budget: the piecewise-constant display of
the patch solution differs from the path-traced image by more than the
target's noise, and that difference sets a floor under the parameter
error; the report shows it.

Each optimisation run is one resumable piece (:mod:`si_mitsuba.study.runner`),
as is each case's target image; every piece's signature holds the whole
scale.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from si_mitsuba.study.report import Figure, Finding, Section, Table
from si_mitsuba.study.scaffold import Scale, sampler
from si_mitsuba.study.scaffold import integrator_dict as si_integrator_dict
from si_mitsuba.study.timing import timed

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell_box.xml"
START = 0.5  # the starting guess of every unknown number
THRESHOLD = 0.02  # the parameter error whose first reach is timed
TARGET_SEED = 1 << 16  # the target's render seed, apart from the optimisers' 0, 1, ...
GRAD_SEED = 1 << 20  # seed_grad offset: each step's gradient pass on its own samples
BACK = "back"  # the textured case's wall (shape id in the scene file)
BOXES = ("small-box", "large-box")  # left out of the textured case: they hide parts of five texels
TEXELS = 4  # the texture is TEXELS x TEXELS


def _texture() -> np.ndarray:
    """``(4, 4, 3)`` float32: sixteen distinct hues (one per texel, in order)
    at saturation 0.55, their value 0.8 and 0.45 in a checkerboard, so that
    neighbours differ in brightness as well as hue; every channel in [0.2,
    0.8], as plausible paints are."""
    out = np.zeros((TEXELS, TEXELS, 3), np.float32)
    for row in range(TEXELS):
        for col in range(TEXELS):
            value = 0.8 if (row + col) % 2 == 0 else 0.45
            out[row, col] = colorsys.hsv_to_rgb((row * TEXELS + col) / TEXELS**2, 0.55, value)
    return out


TEXTURE = _texture()
"""The back wall's reflectance in the ``texture`` case (rows of the bitmap)."""


@dataclass(frozen=True)
class InverseScale(Scale):
    """The study's scale: image size, samples per pixel of each step's image
    (both methods), learning rate (decayed by ``lr_decay`` over each run),
    the targets' spp, stochastic iteration's lines, adjoint steps and
    primal steps per optimiser step; per case the Adam steps, the decay of
    the learning rate and the patch budgets (``walls``: ``iterations``,
    ``lr_decay``, ``patches``, the first also run with the ``patch``
    display; ``texture``: ``texture_iterations``, ``texture_lr_decay``,
    ``texture_patches``, ``texture_render_steps``, ``texture_adjoint_steps``); the numbers of views of the walls' cases
    (``view_counts``) and of the texture's (``texture_views``), the spp
    per view of a case of several (``views_spp``) and of its targets
    (``views_target_spp``, 0: ``target_spp``); and the
    surface objective's (``surface_*``: Adam steps and learning rate,
    patches, lines, primal and adjoint steps per optimiser step, the steps
    of the floor's reference solution, prb's orthographic image size);
    ``pace``: the walls' cases also run stochastic iteration at the
    optimisation pace (patches, lines and steps left to the rule, design
    5.13)."""

    res: int
    spp: int
    iterations: int
    lr: float
    lr_decay: float
    target_spp: int
    patches: tuple
    lines: int
    adjoint_steps: int
    texture_iterations: int
    texture_lr_decay: float
    texture_patches: tuple
    render_steps: int = 1
    view_counts: tuple = (1, 4, 8, 16)
    views_spp: int = 1
    views_target_spp: int = 0  # 0: target_spp
    texture_views: int = 8
    # 48 unknowns, each seen by a few patches: at the walls' 4 / 2 steps the texel values' noise kept the error
    # at 2.1 %; at 12 / 6 (0.17 s a step, still half of prb's) it stayed below 2 % from step 107 (final 1.0 %)
    texture_render_steps: int = 12
    texture_adjoint_steps: int = 6
    surface_iterations: int = 80
    # A tenth of the lamp's largest start value, as the walls' lr is of theirs (0.05 on 0.5): Adam's steps are about
    # lr in size, so at 0.5 the red channel's 7 units took most of 40 steps for either method, which measured
    # nothing but the travel.
    surface_lr: float = 1.5
    surface_patches: int = 1024
    # The lamp is the scene's one source of light: its gradient is (g . L) / Le from the gradient chain's mean,
    # which goes on scaled across the lamp's changes (design 5.13, "One source of light"), so one primal step of
    # 32^2 x 6 lines an optimiser step is enough (benchmarks/bench_surface.py: Adam below 2 % from steps 32-33 in
    # 3 of 4 seed sets, as with exact gradients); the adjoint steps serve where the identity does not.
    surface_lines: int = 32
    surface_render_steps: int = 1
    surface_adjoint_steps: int = 2
    surface_reference_steps: int = 2000
    surface_res: int = 64
    pace: bool = True


QUICK = InverseScale(
    res=64,
    spp=4,
    iterations=150,
    lr=0.05,
    lr_decay=0.1,
    target_spp=1024,
    patches=(1024,),
    lines=32,
    adjoint_steps=2,
    render_steps=4,
    texture_iterations=150,
    # The texture's error levels off near 2 % for stochastic iteration (prb's near 0.5 %), so its
    # runs end at a tenth of the walls' last rate: at 0.1 stochastic iteration's noise keeps it at 3 %.
    texture_lr_decay=0.01,
    # 648 patches: the back wall's triangles cut 8 x 8, on the texel grid (back_wall_cells)
    texture_patches=(700,),
    # The quick scale's views: 1 and 8 (4 and 16 at the full scale), their targets at 256 spp a view.
    view_counts=(1, 8),
    views_target_spp=256,
    surface_iterations=80,
)
FULL = InverseScale(
    res=128,
    spp=4,
    iterations=400,
    lr=0.05,
    lr_decay=0.1,
    target_spp=4096,
    patches=(1024, 256, 4096),
    lines=32,
    adjoint_steps=2,
    render_steps=4,
    texture_iterations=400,
    texture_lr_decay=0.01,
    texture_patches=(700, 2600),  # 648 and 2578 patches: 8 x 8 and 16 x 16, on the texel grid
    views_spp=4,
    surface_iterations=200,
)


def scale(full: bool) -> InverseScale:
    return FULL if full else QUICK


# ------------------------------------------------------------ the cases
@dataclass(frozen=True)
class Case:
    """One inverse problem: the scene, the parameters recovered (``keys`` of
    ``mi.traverse``), and which of the scale's budgets it runs at; ``views``
    sensors (the scene's own, then copies moved around it:
    :func:`view_offsets`), ``objective`` ``image`` (the image MSE summed over
    the views) or ``surface`` (the floor's patch radiance: the lamp's
    radiance recovered, prb through an orthographic view of the floor), and
    the aim of the speed-up over prb its finding checks."""

    name: str  # prefix of its pieces' keys and files ("" for walls: their names from before the second case)
    title: str  # what is recovered, in words
    unknowns: str  # the recovered numbers, in words (axis label, findings)
    keys: tuple
    textured: bool  # the back wall with the bitmap TEXTURE (else the scene file as it is)
    patch_display: bool  # also a run with the patch display at the first budget (its floor)
    views: int = 1
    objective: str = "image"
    aim: float = 1.0

    def key(self, base: str) -> str:
        return f"{self.name}_{base}" if self.name else base

    def patches(self, sc) -> tuple:
        if self.objective == "surface":
            return (sc.surface_patches,)
        return sc.texture_patches if self.textured else sc.patches

    def iterations(self, sc) -> int:
        if self.objective == "surface":
            return sc.surface_iterations
        return sc.texture_iterations if self.textured else sc.iterations

    def lr(self, sc) -> float:
        return sc.surface_lr if self.objective == "surface" else sc.lr

    def steps(self, sc) -> tuple:
        """Stochastic iteration's ``(render_steps, adjoint_steps)`` per optimiser step (its hand settings)."""
        if self.objective == "surface":
            return sc.surface_render_steps, sc.surface_adjoint_steps
        if self.textured:
            return sc.texture_render_steps, sc.texture_adjoint_steps
        return sc.render_steps, sc.adjoint_steps

    def lr_decay(self, sc) -> float:
        return sc.texture_lr_decay if self.textured else sc.lr_decay

    def scene(self, sc):
        import mitsuba as mi

        if self.objective == "surface":  # the shapes keep their ids (no merged meshes)
            return mi.load_file(str(SCENE), resx=str(sc.res), resy=str(sc.res), optimize=False)
        return scene_with(sc.res, self.textured, self.views)


SURFACE_KEY = "light.emitter.radiance.value"
SURFACE_START = 0.6  # the surface objective's start: this fraction of the lamp's radiance
SURFACE_SHAPE = "floor"


def cases(sc) -> tuple:
    """The cases of scale ``sc``: the walls from each of ``view_counts``
    views (the first from one: the case of the study's first round), the
    texture from ``texture_views``, the surface objective."""
    walls = ("red.reflectance.value", "green.reflectance.value", "white.reflectance.value")
    out = [
        Case(
            "" if k == 1 else f"views{k}",
            "the Cornell box's reflectances" + ("" if k == 1 else f" from {k} views"),
            "the 9 reflectances",
            walls,
            textured=False,
            patch_display=k == 1,
            views=k,
            aim={1: 1.0, 8: 3.0, 16: 5.0}.get(k, 1.0),
        )
        for k in sc.view_counts
    ]
    views = sc.texture_views
    out.append(
        Case(
            "texture",
            "the back wall's 4x4 texture" + ("" if views == 1 else f" from {views} views"),
            f"the {TEXELS * TEXELS * 3} texel values",
            (f"{BACK}.bsdf.reflectance.data",),  # a nested BSDF is named after its shape
            textured=True,
            patch_display=False,
            views=views,
        )
    )
    out.append(
        Case(
            "surface",
            "the lamp's radiance from the floor (a surface objective)",
            "the lamp's 3 radiance values",
            (SURFACE_KEY,),
            textured=False,
            patch_display=False,
            objective="surface",
            aim=5.0,
        )
    )
    return tuple(out)


WALLS = cases(QUICK)[0]


VIEW_STEP = 0.25  # the spacing of the views' origins (scene units; the box is 2 wide, the camera 3.9 away)


def view_offsets(views: int) -> list:
    """``(dx, dy)`` of the ``views`` sensors' origins from the scene's own
    (the first, ``(0, 0)``): the points of a 5 x 5 grid of spacing
    :data:`VIEW_STEP`, nearest first; every sensor looks at the scene's
    target."""
    grid = [(i, j) for i in range(-2, 3) for j in range(-2, 3)]
    grid.sort(key=lambda p: (p[0] ** 2 + p[1] ** 2, np.arctan2(p[1], p[0])))
    if views > len(grid):
        from si_mitsuba.errors import StudyError

        raise StudyError(f"view_offsets: at most {len(grid)} views, got {views}")
    return [(VIEW_STEP * i, VIEW_STEP * j) for i, j in grid[:views]]


def scene_with(res: int, textured: bool, views: int = 1):
    """The Cornell box of :data:`SCENE` at ``res`` x ``res``, textured
    (:func:`textured_scene`) or as in the file, seen by ``views`` sensors:
    the file's, then copies at :func:`view_offsets`."""
    import copy
    import tempfile
    import xml.etree.ElementTree as ET

    import mitsuba as mi

    import si_mitsuba  # noqa: F401  (registers the plugins the XML names)
    from si_mitsuba.errors import StudyError

    root = ET.parse(SCENE).getroot()
    sensor = root.find("sensor")
    lookat = None if sensor is None else sensor.find("transform/lookat")
    if lookat is None:
        raise StudyError(f"scene_with: {SCENE} has no <sensor> with a <lookat> to copy")
    origin = [float(v) for v in lookat.get("origin").split(",")]
    at = list(root).index(sensor)
    for k, (dx, dy) in enumerate(view_offsets(views)[1:], start=1):
        view = copy.deepcopy(sensor)
        view.find("transform/lookat").set("origin", f"{origin[0] + dx:.4f}, {origin[1] + dy:.4f}, {origin[2]:.4f}")
        root.insert(at + k, view)
    with tempfile.TemporaryDirectory() as tmp:
        if textured:
            _texture_root(root, Path(tmp) / "back.exr")
        return mi.load_string(ET.tostring(root, encoding="unicode"), resx=str(res), resy=str(res))


def textured_scene(res: int, views: int = 1):
    """The Cornell box of :data:`SCENE` at ``res`` x ``res`` with the back
    wall's ``<ref id="white"/>`` replaced by its own diffuse BSDF
    (``back.bsdf`` in ``mi.traverse``) whose reflectance is the bitmap :data:`TEXTURE`
    (``raw``, nearest filtering: piecewise constant, 16 unknown colours),
    and without the two boxes (:data:`BOXES`): with them in place parts of
    five texels are hidden from the camera and seen only through indirect
    light, and from the grey start ``prb`` stalls at 10 % parameter error
    (the hidden texels at 10-55 %), above any threshold either method could
    be timed to. The XML is edited in memory (the file is shared with other
    studies), and the texture written to a temporary EXR for the loader,
    which reads it at load."""
    return scene_with(res, True, views)


def _texture_root(root, exr: Path) -> None:
    """Edit the scene's XML ``root`` in place for :func:`textured_scene`,
    the texture written to ``exr`` (read when the scene loads)."""
    import xml.etree.ElementTree as ET

    import mitsuba as mi

    from si_mitsuba.errors import StudyError

    for box in BOXES:
        shape = root.find(f"shape[@id='{box}']")
        if shape is None:
            raise StudyError(f"textured_scene: {SCENE} has no shape {box!r} to leave out")
        root.remove(shape)
    back = root.find(f"shape[@id='{BACK}']")
    ref = None if back is None else back.find("ref")
    if ref is None:
        raise StudyError(f"textured_scene: {SCENE} has no shape {BACK!r} with a <ref> BSDF to replace")
    back.remove(ref)
    bsdf = ET.SubElement(back, "bsdf", type="diffuse")
    texture = ET.SubElement(bsdf, "texture", type="bitmap", name="reflectance")
    mi.Bitmap(TEXTURE).write(str(exr))
    ET.SubElement(texture, "string", name="filename", value=str(exr))
    ET.SubElement(texture, "string", name="filter_type", value="nearest")
    ET.SubElement(texture, "boolean", name="raw", value="true")


def back_wall_cells(integrator) -> int:
    """``n``: the back wall's two triangles are each cut into ``n^2``
    sub-triangles, whose edges lie on the lines ``u, v, u - v = k / n`` of
    the wall's uv square; a multiple of :data:`TEXELS` puts every texel
    edge on them, so each patch lies inside one texel."""
    (rec,) = [r for r in integrator.atlas.shapes if r.name == BACK]
    return int(round(np.sqrt(rec.total / 2)))


# ------------------------------------------------------------ the runs
def _values(params, keys) -> np.ndarray:
    """The numbers of ``keys`` in ``params``, flat, float64."""
    return np.concatenate([np.asarray(params[k], np.float64).ravel() for k in keys])


def _truth(scene, case: Case) -> np.ndarray:
    import mitsuba as mi

    return _values(mi.traverse(scene), case.keys)


def orthographic_floor(res: int) -> dict:
    """The surface case's sensor for prb: orthographic, at y = 0.95 (below
    the lamp at 0.99) looking down at the whole floor (y = -1)."""
    import mitsuba as mi

    return {
        "type": "orthographic",
        "near_clip": 0.001,
        "far_clip": 10.0,
        "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0.95, 0], target=[0, -1, 0], up=[0, 0, -1]),
        "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
        "sampler": {"type": "independent"},
    }


def _target_piece(sc, case: Case):
    def compute(key, ckpt):
        import mitsuba as mi

        scene = case.scene(sc)
        path = mi.load_dict({"type": "path", "max_depth": -1})
        if case.objective == "surface":
            from si_mitsuba import surface_radiance

            sensor = mi.load_dict(orthographic_floor(sc.surface_res))
            image, seconds = timed(
                lambda: mi.render(scene, sensor=sensor, integrator=path, spp=sc.target_spp, seed=TARGET_SEED)
            )
            # (with the first shot of area lights, as the run has it: the least noisy floor)
            reference = mi.load_dict(integrator_dict("si", sc, sc.surface_patches, case=case))
            reference.step(scene, sc.surface_reference_steps)
            floor = surface_radiance(scene, None, [SURFACE_SHAPE], integrator=reference).radiance
            return {
                "images": [np.asarray(image, np.float32).tolist()],
                "floor": np.asarray(floor, np.float64).tolist(),
                "seconds": seconds,
                "truth": _truth(scene, case).tolist(),
            }
        images, seconds = [], 0.0
        spp = sc.target_spp if case.views == 1 or not sc.views_target_spp else sc.views_target_spp
        for k in range(case.views):
            image, dt = timed(lambda k=k: mi.render(scene, sensor=k, integrator=path, spp=spp, seed=TARGET_SEED + k))
            images.append(np.asarray(image, np.float32).tolist())
            seconds += dt
        return {"images": images, "seconds": seconds, "truth": _truth(scene, case).tolist()}

    return compute


def integrator_dict(method: str, sc, patches: int | None = None, display: str | None = None, case=None) -> dict:
    """The integrator of a run: ``prb`` (unbounded depth, Mitsuba's Russian
    roulette) or ``stochastic_iteration`` with ``patches`` and ``display``
    (``nee``, the default, or the piecewise-constant ``patch``) and the
    primal and adjoint steps of ``case`` (:meth:`Case.steps`; None: the
    walls'); for the surface objective with the scale's ``surface_*`` lines
    and the first shot of area lights; ``patches`` None: the optimisation
    pace (nothing but the display set)."""
    if method == "prb":
        return {"type": "prb", "max_depth": -1}
    if patches is None:  # the optimisation pace: patches, lines, render and adjoint steps by the rule
        return si_integrator_dict(display=display or "nee", sampler=sampler("pcg32", 0))
    surface = case is not None and case.objective == "surface"
    render_steps, adjoint_steps = (sc.render_steps, sc.adjoint_steps) if case is None else case.steps(sc)
    return si_integrator_dict(
        patches=int(patches),
        lines=sc.surface_lines if surface else sc.lines,
        display=display or "nee",
        adjoint_steps=int(adjoint_steps),
        render_steps=int(render_steps),
        emitter_shot=surface,  # the lamp's light by shadow rays (design 5.4.2): what the surface objective needs
        sampler=sampler("pcg32", 0),
    )


def run_settings(method: str, sc, patches: int | None = None, display: str | None = None, case=None) -> dict:
    """A run piece's settings (its signature, :func:`si_mitsuba.study.runner.signature`):
    the method, the display its record names (``None`` for prb), the
    integrator, and the case's views and objective. Pieces stored before the
    record named its display (a boolean ``gather``) have another signature,
    so they are recomputed."""
    objective = "image" if case is None else case.objective
    return {
        "method": method,
        "display": display,
        "integrator": integrator_dict(method, sc, patches, display, case),
        "views": 1 if case is None else case.views,
        "objective": objective,
        # several views: stochastic iteration through render_views (pieces of the plain loop are recomputed)
        "one_pass": method != "prb" and case is not None and case.views > 1,
    }


def _start(value, case: Case):
    """``value``'s type and shape, every number :data:`START` (the surface
    case: :data:`SURFACE_START` times its own)."""
    import mitsuba as mi

    if case.objective == "surface":
        return type(value)(*(float(SURFACE_START * v) for v in np.asarray(value, np.float64).ravel()))
    if isinstance(value, mi.TensorXf):
        return mi.TensorXf(np.full(value.shape, START, np.float32))
    return type(value)(START)


def _run_piece(
    sc, case: Case, target, method, patches=None, display=None, one_pass: bool = False, seed_offset: int = 0
):
    """The run of ``method`` on ``case`` (a piece's ``compute``); ``one_pass``:
    the views' images from ``render_views`` (one derivative pass for all of
    them, ``si_mitsuba.transport.gradients.views``) instead of a loop of
    ``mi.render`` (``benchmarks/bench_walls_gradient.py`` compares the two;
    the study's stochastic-iteration runs of several views use the helper);
    ``seed_offset``: added to every image's ``seed`` and ``seed_grad`` (the
    study's runs: 0; the benchmark's other sets of camera samples)."""

    def compute(key, ckpt):
        import drjit as dr
        import mitsuba as mi

        scene = case.scene(sc)
        truth = _truth(scene, case)
        params = mi.traverse(scene)
        integrator = mi.load_dict(integrator_dict(method, sc, patches, display, case))
        refs = [mi.TensorXf(np.asarray(image, np.float32)) for image in target["images"]]
        opt = mi.ad.Adam(lr=case.lr(sc))
        for k in case.keys:
            opt[k] = _start(params[k], case)
        params.update(opt)
        iterations = case.iterations(sc)
        spp = sc.spp if case.views == 1 else sc.views_spp
        seconds, errors, losses = [], [], []
        loss_of = _surface_loss(scene, params, integrator, method, sc, target) if case.objective == "surface" else None

        def optimiser_step(i):
            seed = i + seed_offset
            if loss_of is not None:
                loss = loss_of(i)
            else:
                loss = 0.0
                if one_pass:
                    from si_mitsuba.transport.gradients.views import render_views

                    images = render_views(
                        scene, params, range(len(refs)), integrator, seed=seed, seed_grad=GRAD_SEED + seed, spp=spp
                    )
                else:  # one round: the views share the primal step
                    images = [
                        mi.render(
                            scene,
                            params,
                            integrator=integrator,
                            sensor=v,
                            spp=spp,
                            seed=seed,
                            seed_grad=GRAD_SEED + seed,
                        )
                        for v in range(len(refs))
                    ]
                for image, ref in zip(images, refs):
                    loss = loss + dr.mean(dr.square(image - ref), axis=None) / len(refs)
            dr.backward(loss)
            opt.set_learning_rate(case.lr(sc) * case.lr_decay(sc) ** (i / iterations))
            opt.step()
            for k in case.keys:
                opt[k] = dr.maximum(opt[k], 0.0) if case.objective == "surface" else dr.clip(opt[k], 1e-3, 0.999)
            params.update(opt)
            dr.eval(loss, [params[k] for k in case.keys])
            return loss

        for i in range(iterations):
            loss, dt = timed(lambda i=i: optimiser_step(i))
            seconds.append(dt)
            x = _values(params, case.keys)
            errors.append(float(np.abs(x - truth).sum() / np.abs(truth).sum()))
            losses.append(float(np.asarray(loss).ravel()[0]))
        rec = {
            "method": method,
            "patches": patches,
            "display": display,
            "views": case.views,
            "objective": case.objective,
            "step_seconds": seconds,
            "param_error": errors,
            "loss": losses,
            "final": x.tolist(),
        }
        if method != "prb":
            rec["patch_count"] = int(integrator.atlas.count)
            if case.textured:
                rec["back_cells"] = back_wall_cells(integrator)
        return rec

    return compute


def _surface_loss(scene, params, integrator, method: str, sc, target):
    """``loss(i)`` of the surface case: for stochastic iteration the
    area-weighted MSE of the floor's patch radiance against the reference
    solution (``si_mitsuba.surface_radiance``, no camera); for prb the image
    MSE through :func:`orthographic_floor` against path's image."""
    import drjit as dr
    import mitsuba as mi

    if method == "prb":
        sensor = mi.load_dict(orthographic_floor(sc.surface_res))
        ref = mi.TensorXf(np.asarray(target["images"][0], np.float32))

        def image_loss(i):
            image = mi.render(
                scene, params, integrator=integrator, sensor=sensor, spp=sc.spp, seed=i, seed_grad=GRAD_SEED + i
            )
            return dr.mean(dr.square(image - ref), axis=None)

        return image_loss
    from si_mitsuba import surface_radiance

    floor_target = mi.Color3f(np.asarray(target["floor"], np.float32))

    def surface_loss(i):
        floor = surface_radiance(scene, params, [SURFACE_SHAPE], integrator=integrator)
        return dr.sum(floor.area * dr.square(floor.radiance - floor_target), axis=None) / dr.sum(floor.area)

    return surface_loss


def time_to(threshold: float, run: dict, first: bool = False, stay: bool = True) -> tuple[float, int | None]:
    """``(seconds, step)`` when ``run``'s parameter error gets below
    ``threshold`` and, with ``stay``, stays below it to the run's end
    (without: its first touch, which a noisy curve may leave again;
    :func:`si_mitsuba.study.metrics.stays_below`, strictly below): the
    step times summed from the second step on (with ``first``, from the
    first: JIT compilation and the atlas build included); ``(nan, None)``
    when it never does."""
    from si_mitsuba.study.metrics import stays_below

    t = np.cumsum(run["step_seconds"]) - (0.0 if first else run["step_seconds"][0])
    hit = stays_below(run["param_error"], threshold, stay=stay)
    if hit is None:
        return float("nan"), None
    return float(t[hit]), hit + 1


def _label(key: str, run: dict) -> str:
    if run["method"] == "prb":
        return "prb"
    if run.get("patches", 0) is None:
        return f"SI pace ({run['patch_count']} patches)"
    return f"SI {run['patch_count']} patches" + ("" if run["display"] == "nee" else f", {run['display']} display")


# ------------------------------------------------------------ the study
def study(out: Path, sc, progress: bool = True) -> list[Section]:
    """One section per case (:func:`cases`): its target, its runs, a figure,
    a table and findings; both cases' summaries in ``summary.json``."""
    import si_mitsuba  # noqa: F401
    from si_mitsuba.study.output import write_json

    sc = InverseScale.of(sc)
    out = Path(out)
    sections, summary = [], {"scale": sc.as_dict(), "cases": {}}
    for case in cases(sc):
        section, summary["cases"][case.name or "walls"] = _case_study(out, sc, case, progress)
        sections.append(section)
    write_json(out / "summary.json", summary)
    return sections


def _case_study(out: Path, sc: InverseScale, case: Case, progress: bool) -> tuple[Section, dict]:
    """``(section, summary)`` of one case."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from si_mitsuba.study.output import save_figure
    from si_mitsuba.study.runner import run_pieces

    name = case.name or "walls"
    target = run_pieces(
        out / "pieces",
        {case.key("target"): _target_piece(sc, case)},
        desc=f"inverse ({name}): target",
        progress=progress,
        scale=sc,
        settings={
            case.key("target"): {
                "integrator": "path",
                "seed": TARGET_SEED,
                "case": name,
                "views": case.views,
                "objective": case.objective,
            }
        },
    )[case.key("target")]
    pieces = {case.key("prb"): _run_piece(sc, case, target, "prb")}
    settings = {case.key("prb"): run_settings("prb", sc, case=case)}
    for i, p in enumerate(case.patches(sc)):
        for display in ("nee", "patch") if i == 0 and case.patch_display else ("nee",):
            # (the patch display's file keeps the name of the old records, which a rerun recomputes)
            key = case.key(f"si_p{p}" + ("" if display == "nee" else "_nogather"))
            pieces[key] = _run_piece(sc, case, target, "si", p, display, one_pass=case.views > 1)
            settings[key] = run_settings("si", sc, p, display, case=case)
    if sc.pace and case.objective == "image" and not case.textured:
        pieces[case.key("si_pace")] = _run_piece(sc, case, target, "si", None, "nee", one_pass=case.views > 1)
        settings[case.key("si_pace")] = run_settings("si", sc, None, "nee", case=case)
    runs = run_pieces(
        out / "pieces", pieces, desc=f"inverse ({name}): runs", progress=progress, scale=sc, settings=settings
    )
    runs = {k[len(case.key("")) :]: r for k, r in runs.items()}  # keys without the case's prefix

    # ------------------------------------------------------------ figure
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
    colors = ["k", "tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    for (key, run), color in zip(runs.items(), colors, strict=False):
        t = np.cumsum(run["step_seconds"]) - run["step_seconds"][0]
        style = "--" if run["display"] == "patch" else "-"
        ax1.semilogy(t, run["param_error"], style, color=color, label=_label(key, run))
        ax2.semilogy(t, run["loss"], style, color=color, label=_label(key, run))
    ax1.axhline(THRESHOLD, color="grey", lw=0.8, ls=":")
    ax1.set_ylabel(f"parameter error (relative L1 of {case.unknowns})")
    ax2.set_ylabel("loss (MSE against the target)")
    for ax in (ax1, ax2):
        ax.set_xlabel("wall time, s (first step excluded)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    figure = save_figure(fig, out / ("inverse_error.png" if not case.name else f"inverse_{case.name}_error.png"))

    # ------------------------------------------------------------ table and findings
    rows, summary = [], {"runs": {}}
    for key, run in runs.items():
        t2, n2 = time_to(THRESHOLD, run)
        t2_first, _ = time_to(THRESHOLD, run, first=True)
        _, touch = time_to(THRESHOLD, run, stay=False)
        per_step = float(np.mean(run["step_seconds"][1:])) if len(run["step_seconds"]) > 1 else float("nan")
        tail = run["param_error"][-max(1, len(run["param_error"]) // 10) :]
        rows.append(
            (
                _label(key, run),
                per_step,
                run["step_seconds"][0],
                t2,
                n2 if n2 else "not reached",
                t2_first,
                touch if touch else "never",
                run["param_error"][-1],
                float(np.mean(tail)),
                run["loss"][-1],
            )
        )
        summary["runs"][key] = {
            "label": _label(key, run),
            "time_to_threshold": t2,
            "step_to_threshold": n2,
            "time_to_threshold_with_first": t2_first,
            "first_touch_step": touch,
            "seconds_per_step": per_step,
            "final_error": run["param_error"][-1],
            "tail_error": float(np.mean(tail)),
            "final": run["final"],
        }
    found = findings(runs, case)
    summary["findings"] = [f.__dict__ for f in found]
    table = Table(
        f"Each run: seconds per optimiser step, the first step (JIT compilation, atlas build), the time "
        f"and step from which the parameter error stays below {THRESHOLD:.0%} to the end (first "
        f"step excluded, and included), the step it first touches it, the final error, the mean error "
        f"over the last tenth of the steps, the final loss",
        (
            "run",
            "s / step",
            "first step s",
            f"s to {THRESHOLD:.0%}",
            f"step to {THRESHOLD:.0%}",
            f"s to {THRESHOLD:.0%} (with first)",
            "first touch",
            "final error",
            "last-tenth error",
            "final loss",
        ),
        rows,
    )
    iterations = case.iterations(sc)
    if case.textured:
        cells = sorted({r["back_cells"] for r in runs.values() if "back_cells" in r})
        aligned = all(n % TEXELS == 0 for n in cells)
        what = (
            f"Inverse rendering of the back wall's {TEXELS}x{TEXELS} bitmap reflectance (16 distinct colours, "
            f"nearest filtering: {case.unknowns}; the boxes left out, since they hide parts of five texels "
            f"from the camera; the rest of the scene as in the file and known) "
        )
        patches_text = (
            f" The back wall's triangles are cut into {' and '.join(f'{n}x{n}' for n in cells)} sub-triangles, "
            + (
                "a multiple of the texel grid: every patch lies inside one texel, so each patch's average of the "
                "texture is one texel's colour and each texel's gradient comes from its own patches."
                if aligned
                else "not a multiple of the texel grid: patches straddle texel edges, and their averages mix "
                "neighbouring texels (a blur the display's indirect light carries)."
            )
        )
    elif case.objective == "surface":
        what = (
            "Lighting design: the lamp's radiance (3 numbers) recovered from the floor's radiance, stochastic "
            "iteration by a surface objective (si_mitsuba.surface_radiance: the area-weighted MSE of the floor's "
            f"patch radiance against its solution at the true radiance, {sc.surface_reference_steps} steps; "
            "no camera), prb as its user would, through an orthographic view of the floor "
            f"({sc.surface_res}x{sc.surface_res}) against a path-traced image of it "
        )
        patches_text = ""
    else:
        what = f"Inverse rendering of the Cornell box's three diffuse colours (red, green, white: {case.unknowns[4:]}) "
        patches_text = (
            (
                " The patch display shows each patch's mean radiance as a constant: its image differs from the "
                "path-traced one, and the colours that fit it best are off the scene's by the floor the dashed "
                "curve shows."
            )
            if case.patch_display
            else ""
        )
    if case.views > 1:
        what += (
            f"from {case.views} views (the scene's sensor and {case.views - 1} copies moved around it, "
            f"{VIEW_STEP} apart; the loss the mean of the views' image MSEs, one dr.backward per optimiser step; "
            "stochastic iteration's views rendered by si_mitsuba.render_views: one wavefront for the views' rays, "
            "one primal round and one derivative pass with one adjoint solve of the summed source; prb's a loop "
            "of mi.render) "
        )
    surface = case.objective == "surface"
    target_spp = sc.target_spp if case.views == 1 or not sc.views_target_spp else sc.views_target_spp
    lines = sc.surface_lines if surface else sc.lines
    render_steps, adjoint_steps = case.steps(sc)
    start = f"from {SURFACE_START} x the true radiance" if surface else f"from every unknown at {START}"
    clip = "values kept >= 0" if surface else "values clipped to [0.001, 0.999]"
    text = (
        what + f"from a path-traced target ({target_spp} spp a view, max_depth -1), by mi.ad.Adam "
        f"(lr {case.lr(sc)}, decayed by {case.lr_decay(sc)} over {iterations} steps, {clip}) "
        f"at {sc.spp if case.views == 1 else sc.views_spp} spp per step and view ({sc.res}x{sc.res} images), "
        f"{start}. Stochastic iteration: "
        f"{lines}x{lines} lines x 6 directions, {render_steps} primal step(s) per optimiser step "
        + (
            "(the lamp is the scene's one source of light: its change scales every source, so the primal and "
            "gradient chain's means go on scaled instead of restarting, and its gradient is (g . L) / Le from "
            "the chain's mean, no adjoint iterate: design 5.12, 5.13), the first shot of area lights"
            if surface
            else f"(the mean warm-starts from the current iterate), {adjoint_steps} adjoint steps, the default "
            f"display (nee)"
        )
        + (
            "; and at the optimisation pace (nothing set: patches, lines a step, render and adjoint steps "
            "picked from the film and spp, design 5.13)"
            if sc.pace and not surface and not case.textured
            else ""
        )
        + "; prb: max_depth -1. "
        "Every step's time is read after dr.sync_thread(); the two methods ran one after the other in this "
        "process, so their ratio is of one run on one machine." + patches_text
    )
    caption = (
        f"Parameter error (left) and image loss (right) against wall time for each run; dotted: the "
        f"{THRESHOLD:.0%} threshold"
    )
    caption += (
        "; dashed: stochastic iteration with the piecewise-constant (patch) display." if case.patch_display else "."
    )
    section = Section(
        f"Inverse rendering: {case.title}, stochastic iteration against prb",
        text,
        [Figure(figure, caption)],
        [table],
        findings=found,
    )
    return section, summary


def findings(runs: dict, case: Case = WALLS) -> list[Finding]:
    """The speed-up to :data:`THRESHOLD` of the best stochastic-iteration run
    over prb (``runs`` keyed without the case's prefix), and the floor of the
    patch display."""
    out = []
    t_prb, n_prb = time_to(THRESHOLD, runs["prb"])
    si = {k: r for k, r in runs.items() if r["display"] == "nee"}
    times = {k: time_to(THRESHOLD, r) for k, r in si.items()}
    reached = {k: v for k, v in times.items() if v[1] is not None}
    if reached:
        best = min(reached, key=lambda k: reached[k][0])
        t_si, n_si = reached[best]
        ratio = t_prb / t_si if t_si > 0 else float("nan")
        prb_text = f"prb {t_prb:.2f} s (step {n_prb})" if n_prb else "prb did not reach it"
        measured = (
            f"time to {THRESHOLD:.0%} parameter error (and below it to the end): "
            f"{_label(best, runs[best])} {t_si:.2f} s (step {n_si}), {prb_text}; ratio prb / SI {ratio:.2f}"
        )
        if not n_prb:
            verdict = "confirmed (prb did not reach the threshold)"
        elif ratio >= case.aim:
            verdict = f"confirmed: {ratio:.1f}x faster (aim: {case.aim:g}x)"
        elif ratio > 1:
            verdict = f"partly: {ratio:.1f}x faster, short of the {case.aim:g}x aim"
        else:
            verdict = f"not confirmed: prb {1 / ratio:.1f}x faster (aim: {case.aim:g}x)"
    else:
        measured = (
            f"no stochastic-iteration run stayed below {THRESHOLD:.0%} (final errors "
            + ", ".join(f"{runs[k]['param_error'][-1]:.3f}" for k in si)
            + ")"
            + (f"; prb from {t_prb:.2f} s on" if n_prb else "; nor did prb")
        )
        verdict = "not confirmed"
    out.append(Finding(f"Stochastic iteration's gradients recover {case.title} faster than prb", measured, verdict))
    plain = [r for r in runs.values() if r["display"] == "patch"]
    if plain:
        r = plain[0]
        tail = float(np.mean(r["param_error"][-max(1, len(r["param_error"]) // 10) :]))
        with_nee = [x for x in si.values() if x["patch_count"] == r["patch_count"]]
        other = (
            f"; with nee {np.mean(with_nee[0]['param_error'][-max(1, len(r['param_error']) // 10) :]):.3f}"
            if with_nee
            else ""
        )
        out.append(
            Finding(
                "The piecewise-constant display (patch) sets a floor under the parameter error",
                f"{r['patch_count']} patches, patch display: last-tenth error {tail:.3f}{other}",
                "floor above the threshold" if tail > THRESHOLD else "no floor above the threshold",
            )
        )
    return out


def run(out: Path, full: bool) -> list[Section]:
    return study(out, scale(full))
