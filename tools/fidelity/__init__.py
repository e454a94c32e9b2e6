"""Fidelity of adapted (pseudo-robot) frames against ground-truth robot-domain frames, and visual QA.

``python -m tools.fidelity DATASET_DIR CONVERTED_DATASET`` compares a converted LeRobot dataset with the
``ground_truth/`` of its source dataset folder (the embedded sample has one) and writes
``outputs/fidelity.json``; ``python -m tools.fidelity.suite`` (``make fidelity``) does so for several scenes
(by default the default and the hard sample), converting first where no converted dataset is there.
"""
