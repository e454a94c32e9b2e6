"""Robot and exoskeleton kinematics (a library; knows nothing of stages).

- ``kinematics.descriptions``: the builtin URDFs (``builtin:rizon4``, ``builtin:airexo2``) and path resolution.
- ``kinematics.urdf``: the project's one URDF reader: the float64 tree (limits, mimic joints, mesh
  references) and every ``<visual>`` (origin, mesh and scale or primitive, material colour) for ``render``.
- ``kinematics.chain``: ``ArmKinematics`` (TCP and link poses, batched, differentiable) on pytorch-kinematics.
- ``kinematics.mapping``: encoders -> joints (wrap-around), gripper width, rotation <-> 6D.
"""
