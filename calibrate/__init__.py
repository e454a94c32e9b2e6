"""Two-stage calibration of the exoskeleton (paper Appendix A.2), on the CPU.

* ``calibrate.board`` / ``calibrate.zeros`` / ``calibrate.initial``: ArUco board -> T_camera_base,
  zero-pose jig capture -> encoder zeros.
* ``calibrate.diffrender``: exact ray-cast forward pass with analytic depth gradients and a soft
  silhouette surrogate; ``calibrate.lm`` (default) and ``calibrate.refine`` (Adam) refine
  T_camera_base and the encoder zeros against masks and depth of a play recording.
* ``calibrate.cli``: ``python -m calibrate DATASET``; ``tools.sample.calibration_session`` adds a
  calibration session with ground truth to the sample.
"""
