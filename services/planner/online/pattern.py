"""The sparsity pattern of a QP matrix, collected once (``SegmentQP``)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["SparsePattern"]


class SparsePattern:
    """COO pattern collected once; values are later given in the same order."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.n = 0

    def block(self, r0: int, c0: int, nr: int, nc: int) -> slice:
        """A dense (nr x nc) block at row r0, column c0; its slice of the values."""
        rr, cc = np.meshgrid(np.arange(nr) + r0, np.arange(nc) + c0, indexing="ij")
        self.rows.append(rr.ravel())
        self.cols.append(cc.ravel())
        s = slice(self.n, self.n + nr * nc)
        self.n += nr * nc
        return s

    def node_blocks(self, r0: int, rows_per_node: int, n: int) -> list[slice]:
        """One (rows_per_node x 7) block per node k on the joint columns 14 k..14 k + 6,
        the rows stacked from r0."""
        return [self.block(r0 + rows_per_node * k, 14 * k, rows_per_node, 7)
                for k in range(n)]

    def diag(self, r0: int, c0: int, m: int) -> slice:
        """A diagonal of length m from (r0, c0); its slice of the values."""
        self.rows.append(np.arange(m) + r0)
        self.cols.append(np.arange(m) + c0)
        s = slice(self.n, self.n + m)
        self.n += m
        return s

    def csc(self, shape: tuple[int, int]) -> tuple[sp.csc_matrix, np.ndarray]:
        """The CSC matrix with placeholder values and the permutation COO -> CSC data."""
        rows, cols = np.concatenate(self.rows), np.concatenate(self.cols)
        A = sp.csc_matrix((np.arange(1, self.n + 1, dtype=float), (rows, cols)), shape=shape)
        if A.nnz != self.n:
            raise ValueError("duplicate entries in the QP pattern")
        A.sort_indices()
        return A, A.data.astype(np.int64) - 1
