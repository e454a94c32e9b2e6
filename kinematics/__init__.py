"""Robot and exoskeleton kinematics (a library; knows nothing of stages).

- ``kinematics.descriptions``: the builtin URDFs (``builtin:rizon4``, ``builtin:airexo2``) and path resolution.
- ``kinematics.urdf``: the project's one URDF reader: the float64 tree (limits, mimic joints, mesh
  references) and every ``<visual>`` (origin, mesh and scale or primitive, material colour) for ``render``.
- ``kinematics.chain``: ``ArmKinematics`` (TCP and link poses, batched, float64) in numpy, so the pose path
  never imports torch; its ``*_torch`` twins (differentiable, for ``calibrate``) run pytorch-kinematics,
  imported on first use.
- ``kinematics.mapping``: encoders -> joints (wrap-around), gripper width, rotation <-> 6D.
"""
