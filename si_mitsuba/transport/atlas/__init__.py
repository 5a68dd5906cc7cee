"""The patch atlas (docs/design.md section 5.1): a radiance texture of
exact-area patches over the scene's surfaces.

``geometry.py``    pure geometry: triangle grids, areas, resolutions, the patch codes
``patches.py``     ``PatchAtlas``: the device tables, the lookups of a hit's patch, sampling
``build.py``       ``build_atlas``: shapes and layers, the patch numbering, the materials
                   per patch (textures averaged), their checks, live refreshes
``first_shot.py``  the first shot of point, spot and directional emitters
"""
