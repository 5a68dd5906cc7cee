"""The camera image of a solution (docs/design.md section 5.10): one object
per display, in one registry.

``displays.py``  the ``Display`` protocol, ``nee``, ``patch``, ``gather``,
                 ``smooth`` and the media view; ``DISPLAYS``, ``display_named``
``smooth.py``    the smooth display's interpolation between neighbouring patches
``wavefront.py`` the camera samples of several views in one wavefront, the display traced once
"""
