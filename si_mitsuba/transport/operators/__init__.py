"""The random transport operators ``T*`` (docs/design.md sections 5.3-5.6,
5.9), one protocol for all.

``protocol.py``    ``TransportOperator`` (what the iteration uses) and
                   ``BundleOperator`` (what the pace report and the gradients use)
``directions.py``  ``RandomDirections``: random parallel line bundles, the pace rule
``shooting.py``    ``Shooting``: radiance-proportional shooting
``combined.py``    ``Combined``: a random choice between the two
``control.py``     ``ControlVariate``: random directions with the area-mean control variate
``emitter_shot.py`` ``EmitterShot``: random directions with the emitting patches' light by shadow rays
``media.py``       ``MediaTransport``: the bundles through a medium's voxels, and the view
``build.py``       the one builder: the operator and transport of the settings
"""
