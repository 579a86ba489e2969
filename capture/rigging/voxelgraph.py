"""The voxel volume as a graph: 26-connected inside voxels, edges weighted by the
distance between their centres, for geodesic distances through the volume."""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

#: The 13 "forward" neighbour offsets of the 26-neighbourhood (the others are their negatives).
HALF_OFFSETS = np.array([(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1),
                         (0, 1, 1), (0, 1, -1), (1, 1, 1), (1, 1, -1), (1, -1, 1), (1, -1, -1)])


class VoxelGraph:
    """Inside voxels of ``mask`` (a boolean grid whose border cells are all False) as
    graph nodes, in C order of their grid position.

    lin: (N,) flat grid index of each node; node: flat grid -> node index (-1 outside);
    points: (N, 3) voxel centres (metres); graph: (N, N) symmetric CSR edge lengths.
    """

    def __init__(self, mask: np.ndarray, origin: np.ndarray, size: float):
        mask = np.asarray(mask, bool)
        if mask.ndim != 3:
            raise ValueError(f"mask: expected a 3-D grid, got shape {mask.shape}")
        if (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
                or mask[:, :, 0].any() or mask[:, :, -1].any()):
            raise ValueError("mask: the border cells of the grid must be empty")
        self.shape = mask.shape
        self.size = float(size)
        flat = mask.ravel()
        self.lin = np.flatnonzero(flat)
        n = len(self.lin)
        self.node = np.full(flat.size, -1, np.int32 if n < 2**31 - 1 else np.int64)
        self.node[self.lin] = np.arange(n)
        ijk = np.stack(np.unravel_index(self.lin, self.shape), axis=1)
        self.index = ijk
        self.points = np.asarray(origin, np.float64) + (ijk + 0.5) * self.size
        strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])
        offsets = np.concatenate([HALF_OFFSETS, -HALF_OFFSETS])
        # Neighbours in flat-index order per row, so the CSR arrays come out sorted
        # without a COO round trip.
        order = np.argsort(offsets @ strides)
        offsets = offsets[order]
        lengths = np.linalg.norm(offsets, axis=1) * self.size
        nbr = self.node[self.lin[:, None] + (offsets @ strides)[None, :]]      # (N, 26)
        present = nbr >= 0
        indptr = np.zeros(n + 1, np.int64)
        np.cumsum(present.sum(axis=1), out=indptr[1:])
        indices = nbr[present].astype(np.int32)
        data = np.broadcast_to(lengths, nbr.shape)[present]
        self.graph = sparse.csr_matrix((data, indices, indptr), shape=(n, n))

    def __len__(self) -> int:
        return len(self.lin)

    def nodes_of(self, flat_index: np.ndarray) -> np.ndarray:
        return self.node[np.asarray(flat_index, np.int64)]

    def nearest_node(self, point: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(self.points - np.asarray(point, np.float64), axis=1)))

    def geodesic(self, sources, limit: float = np.inf) -> np.ndarray:
        """(N,) metres along the volume from the nearest of ``sources`` (node indices);
        inf where unreachable (or beyond ``limit``)."""
        src = np.atleast_1d(np.asarray(sources, np.int64))
        # The graph is symmetric, so the directed search gives the undirected distances;
        # asked for undirected ones scipy would first build the transpose (a CSC -> CSR
        # conversion of every edge) on each call: 22 searches took 0.52 s instead of 0.21.
        return csgraph.dijkstra(self.graph, directed=True, indices=src, min_only=True,
                                limit=limit)
