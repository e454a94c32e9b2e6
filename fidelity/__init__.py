"""Fidelity of adapted (pseudo-robot) frames against ground-truth robot-domain frames, and visual QA.

``python -m fidelity DATASET_DIR CONVERTED_DATASET`` compares a converted LeRobot dataset with the
``ground_truth/`` of its source dataset folder (the embedded sample has one) and writes
``outputs/fidelity.json``.
"""
