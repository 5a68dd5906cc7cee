"""A participating medium's volume elements (docs/design.md section 5.9),
below the atlas (which leaves index-matched medium boundaries out).

``volume.py``  ``VolumeElements``: the voxel grid over the medium's box, its
               extinction and albedo, the scene's media and their checks
``phase.py``   the phase functions' direction bins (isotropic, Henyey-Greenstein)
"""
