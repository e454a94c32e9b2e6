"""The contracts: raw recording, calibration, dataset config, per-episode data, output features.

Everything that crosses a module boundary is typed here. See ``../shared/contract/RECORDING.md``
(mirrored in the README) for the specification these types implement.
"""
