"""The embedded sample: a synthetic AirExo-2 session (contract dataset folder) with its ground truth.

``python -m tools.sample --out DIR [--seed 0] [--episodes 3] [--short] [--mode recorded|teleop]``;
see :func:`tools.sample.generate.generate_sample`.
"""
