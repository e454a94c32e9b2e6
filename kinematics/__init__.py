"""Robot and exoskeleton kinematics (a library; knows nothing of stages).

- ``kinematics.descriptions``: the builtin URDFs (``builtin:rizon4``, ``builtin:airexo2``) and path resolution.
- ``kinematics.urdf``: a small float64 URDF reader (tree, limits, mimic joints, mesh references).
- ``kinematics.chain``: ``ArmKinematics`` (TCP and link poses, batched, differentiable) on pytorch-kinematics.
- ``kinematics.mapping``: encoders -> joints (wrap-around), gripper width, rotation <-> 6D.
"""
