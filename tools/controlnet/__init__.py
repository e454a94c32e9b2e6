"""ControlNet refiner tooling: training pairs from robot play data, training, a tiny random base model.

``python -m tools.controlnet train PLAY... --base SD15_DIR --out OUT`` (``make train-controlnet``) and
``python -m tools.controlnet tiny-base OUT`` (random SD-shaped models for CPU demos and tests).
"""
