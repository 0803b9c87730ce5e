"""The host side, plain Python and numpy, never JAX: the scene text format (``scene_file``
parses into the dataclasses of ``description``, with ``FILE:LINE:`` errors), OBJ meshes
(``obj``), the BVH build (``bvh_build``) and image files (``image``: EXR and PNG)."""
