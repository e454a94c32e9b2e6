"""CPU renderer (Open3D ray casting) for robots, exoskeletons and scene parts.

* :mod:`render.urdf_visuals`: every ``<visual>`` of a URDF as meshes in the link frame (cached).
* :mod:`render.renderer`: :class:`~render.renderer.Renderer` (parts moved by transform each frame),
  :class:`~render.renderer.RenderResult`, :func:`~render.renderer.composite`,
  :func:`~render.renderer.part_poses_from_links`.
* :mod:`render.bench`: ``python -m render.bench`` times a Rizon 4 render at 640x360.
"""
