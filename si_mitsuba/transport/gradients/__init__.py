"""Gradients of the patch solution (docs/design.md section 5.13).

``adjoint.py``  the adjoint and tangent iterations of the fixed point, the
                transposed line walk, what can be differentiated, and the two
                derivative passes of ``mi.render`` (``Gradients``)
``one_source.py`` a lamp's gradient without an adjoint iterate, where the
                scene's light has one source (``g . L / Le``)
``pace.py``     the optimisation pace: patches, lines and steps for an
                optimisation (where the user left them unset)
``surface.py``  objectives on surfaces: ``surface_radiance``, the patch radiance
                of named shapes as a differentiable array (no camera)
``views.py``    ``render_views``: K views of one optimiser iteration in one
                derivative pass (one adjoint solve of the summed source)
"""
