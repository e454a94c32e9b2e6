"""Colour <-> depth pairing by stamp, and the frame store that holds an episode's images until then.

Both are shared by the episode ingest and ``read_reference``.
"""

from __future__ import annotations

import numpy as np

from schemas.episode import FrameAllocator
from schemas.recording import PAIR_TOLERANCE_NS


def pair_by_stamp(color_ns: np.ndarray, depth_ns: np.ndarray, tol_ns: int = PAIR_TOLERANCE_NS) -> np.ndarray:
    """For each colour stamp, the index of the depth stamp within ``tol_ns`` (nearest), or -1.

    Both inputs strictly increasing; each depth frame pairs at most once, in order.
    """
    match = np.full(color_ns.shape[0], -1, dtype=np.int64)
    j, nd = 0, depth_ns.shape[0]
    for i, c in enumerate(color_ns.tolist()):
        while j < nd and depth_ns[j] < c - tol_ns:
            j += 1
        best, k = -1, j
        while k < nd and depth_ns[k] <= c + tol_ns:
            if best < 0 or abs(int(depth_ns[k]) - c) < abs(int(depth_ns[best]) - c):
                best = k
            k += 1
        if best >= 0:
            match[i] = best
            j = best + 1
    return match


class FrameStore:
    """Append-only frame storage in large preallocated blocks, drained into one output array.

    Why blocks: a list of per-frame arrays followed by one big output array needs twice the
    episode's memory, because freed small arrays stay in the allocator's heap. Blocks of at least
    ``BLOCK_BYTES`` are separate mappings that go back to the OS as soon as they are drained, so the
    peak is the output plus about one block.

    With ``allocate`` (a :class:`~schemas.episode.FrameAllocator`; the pipeline's gives memory maps of
    files) the blocks and the output come from it instead, and each finished block and each drained
    part of the output is ``release``-d: the frames then live on disk and the resident memory stays
    about two blocks (of ``FILE_BLOCK_BYTES``) whatever the episode's length.
    """

    BLOCK_BYTES = 40 * 2**20  # above glibc's largest mmap threshold (32 MiB): freed blocks leave the heap
    FILE_BLOCK_BYTES = 8 * 2**20  # no heap to escape for a file's blocks: small, so little is ever resident
    MAX_BLOCK_FRAMES = 1024

    def __init__(self, dtype: type, allocate: FrameAllocator | None = None) -> None:
        self.dtype = np.dtype(dtype)
        self.shape: tuple[int, ...] | None = None
        self.allocate = allocate
        self._blocks: list[np.ndarray | None] = []
        self._per_block = 1
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def _new(self, shape: tuple[int, ...]) -> np.ndarray:
        return np.empty(shape, dtype=self.dtype) if self.allocate is None else self.allocate(shape, self.dtype)

    def append(self, frame: np.ndarray) -> None:
        if self.shape is None:
            self.shape = tuple(frame.shape)
            nbytes = max(1, int(np.prod(self.shape)) * self.dtype.itemsize)
            target = self.BLOCK_BYTES if self.allocate is None else self.FILE_BLOCK_BYTES
            self._per_block = int(min(self.MAX_BLOCK_FRAMES, max(1, -(-target // nbytes))))
        if frame.shape != self.shape:  # callers check sizes first; this guards the store itself
            raise ValueError(f"frame shape {frame.shape} != {self.shape}")
        block, row = divmod(self._n, self._per_block)
        if row == 0:
            self._blocks.append(self._new((self._per_block, *self.shape)))
        arr = self._blocks[block]
        assert arr is not None
        arr[row] = frame
        self._n += 1
        if self.allocate is not None and row == self._per_block - 1:
            self.allocate.release(arr)  # full: its frames are on disk, its pages need not stay resident

    def drain(self, indices: np.ndarray, empty_shape: tuple[int, ...]) -> np.ndarray:
        """Frames at ``indices`` (strictly increasing) as one array; the store is emptied as it goes."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size > 1 and np.any(np.diff(idx) <= 0):
            raise ValueError("drain indices must be strictly increasing")
        out = self._new((idx.size, *(self.shape or empty_shape)))
        blocks = idx // self._per_block
        bounds = np.searchsorted(blocks, np.arange(len(self._blocks) + 1))  # indices sorted -> one run per block
        for b in range(len(self._blocks)):
            i0, i1 = int(bounds[b]), int(bounds[b + 1])
            if i1 > i0:
                # Straight into the output: fancy indexing, or take's default mode="raise", would first
                # build a block-sized temporary. The indices are valid by construction.
                np.take(self._blocks[b], idx[i0:i1] - b * self._per_block, axis=0, out=out[i0:i1], mode="clip")
                if self.allocate is not None:
                    self.allocate.release(out)
            self._blocks[b] = None  # every later index is in a later block
        self._blocks.clear()
        self._n = 0
        return out
