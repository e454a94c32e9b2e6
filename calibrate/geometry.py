"""Points spread evenly over the exoskeleton's visual surfaces, per link, for the soft silhouette."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from render.urdf_visuals import load_visuals


@dataclass(frozen=True)
class SurfaceSamples:
    """Surface points of a URDF's visuals, each in the frame of the link it belongs to."""

    link_names: tuple[str, ...]  # links that have visuals, in URDF order
    points_link: np.ndarray  # (P, 3) float64, metres, in the point's link frame
    link_index: np.ndarray  # (P,) int64 index into link_names
    spacing_m: float

    def transformed(self, T_link: np.ndarray) -> np.ndarray:
        """(P, 3) points moved by per-link transforms ``T_link`` (n_links, 4, 4) (points are grouped by link)."""
        out = np.empty_like(self.points_link)
        bounds = np.searchsorted(self.link_index, np.arange(len(self.link_names) + 1))
        for li in range(len(self.link_names)):
            sl = slice(bounds[li], bounds[li + 1])
            out[sl] = self.points_link[sl] @ T_link[li, :3, :3].T + T_link[li, :3, 3]
        return out

    def subset(self, stride: int) -> SurfaceSamples:
        """Every ``stride``-th point (a coarser cloud for a low-resolution pyramid level).

        Points come out of Poisson-disk sampling in no spatial order, so striding thins the cloud
        evenly rather than dropping whole regions.
        """
        if stride <= 1:
            return self
        return SurfaceSamples(self.link_names, self.points_link[::stride], self.link_index[::stride],
                              self.spacing_m * float(np.sqrt(stride)))


def sample_surfaces(urdf_path: str | Path, spacing_m: float = 0.003, seed: int = 0) -> SurfaceSamples:
    """Poisson-disk samples about ``spacing_m`` apart on every visual of the URDF (trimesh).

    Even spacing matters more than randomness here: a Gaussian splat of width ~ the spacing then
    covers the surface without holes, so the soft silhouette is smooth inside and falls off only
    at the true outline.
    """
    visuals = load_visuals(urdf_path)
    # trimesh warns whenever Poisson-disk rejection falls a few points short of the count: expected.
    trimesh_log = logging.getLogger("trimesh")
    level = trimesh_log.level
    trimesh_log.setLevel(logging.ERROR)
    try:
        return _sample(visuals, spacing_m, seed)
    finally:
        trimesh_log.setLevel(level)


def _sample(visuals: list, spacing_m: float, seed: int) -> SurfaceSamples:
    names: list[str] = []
    points, index = [], []
    for i, vis in enumerate(visuals):
        if vis.link not in names:
            names.append(vis.link)
        mesh = trimesh.Trimesh(vis.vertices_link, vis.triangles, process=False)
        count = max(int(np.ceil(mesh.area / spacing_m**2)), 8)
        pts, _ = trimesh.sample.sample_surface_even(mesh, count, radius=0.6 * spacing_m, seed=seed + i)
        if len(pts) == 0:
            pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed + i)
        points.append(np.asarray(pts, dtype=np.float64))
        index.append(np.full(len(pts), names.index(vis.link), dtype=np.int64))
    pts, idx = np.concatenate(points), np.concatenate(index)
    order = np.argsort(idx, kind="stable")  # grouped by link: one matrix product per link to pose them
    return SurfaceSamples(tuple(names), pts[order], idx[order], spacing_m)
