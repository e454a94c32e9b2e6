"""Identity visual stage: the adapted frames are the recorded ones (stand-in until masks/inpaint exist)."""

from __future__ import annotations

from schemas.episode import IngestedEpisode, VisualEpisode


def passthrough(ep: IngestedEpisode) -> VisualEpisode:
    """Return the episode's own RGB-D frames as its ``VisualEpisode``.

    The arrays are handed on as they are (no copy): they may be read-only memory maps of the
    pipeline cache, which lets the cache link rather than copy them, and nothing downstream
    writes into stage outputs.
    """
    return VisualEpisode(rgb=ep.rgb, depth_mm=ep.depth_mm)
