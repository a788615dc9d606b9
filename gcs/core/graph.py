"""Communication graphs: edge sets, Laplacians, spanning trees (Eq. 9, docs/paper.md S10).

An edge (src, dst) means dst receives src's state: a_{dst,src} = 1 in the paper's
notation. Vehicles are 0-based indices.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def laplacian(n: int, edges: Sequence[tuple[int, int]]) -> np.ndarray:
    """Laplacian L (n, n) of Eq. 9: l_ii = Σ_j a_ij, l_ij = −a_ij, with a_ij = 1 for edge (j, i)."""
    L = np.zeros((n, n))
    for src, dst in edges:
        L[dst, src] -= 1.0
        L[dst, dst] += 1.0
    return L


def has_spanning_tree(n: int, edges: Sequence[tuple[int, int]]) -> bool:
    """Whether the directed graph has a directed spanning tree (some root reaches every node)."""
    out: list[list[int]] = [[] for _ in range(n)]
    for src, dst in edges:
        out[src].append(dst)
    for root in range(n):
        seen = {root}
        stack = [root]
        while stack:
            for nxt in out[stack.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append(nxt)
        if len(seen) == n:
            return True
    return False


def laplacian_eigenvalues(n: int, edges: Sequence[tuple[int, int]]) -> np.ndarray:
    """Eigenvalues of L sorted by real part, then imaginary part (complex for directed graphs)."""
    ev = np.linalg.eigvals(laplacian(n, edges))
    ev = np.where(np.abs(ev.imag) < 1e-12, ev.real, ev)
    return np.array(sorted(ev, key=lambda z: (round(z.real, 9), z.imag)))


@dataclass(frozen=True)
class EdgeSet:
    """The fleet's reads of the network, one row per (receiver, sender) pair, incl. self reads.

    Row layout: rows are sorted by receiver ``dst``; each receiver's segment starts
    with its *self read* (src = dst = i, delay class τ_ii), followed by its neighbour
    links. Because every segment is non-empty, ``np.add.reduceat(x, starts)`` sums any
    per-row quantity per receiver in one call.

    Arrays (E rows): ``src``, ``dst`` (int), ``delay_class`` (int), ``is_self`` (bool);
    ``starts`` (n,) first row of each receiver; ``self_rows`` (n,) = ``starts``.
    ``link_index``: map (src, dst) -> row, for neighbour links only.
    """

    n: int
    src: np.ndarray
    dst: np.ndarray
    delay_class: np.ndarray
    is_self: np.ndarray
    starts: np.ndarray
    link_index: dict[tuple[int, int], int]

    @property
    def rows(self) -> int:
        return int(self.src.shape[0])

    @property
    def self_rows(self) -> np.ndarray:
        return self.starts

    @staticmethod
    def build(
        n: int,
        links: dict[tuple[int, int], int] | Sequence[tuple[int, int, int]],
        self_class: int,
    ) -> EdgeSet:
        """Build from links ``{(src, dst): delay_class}`` (or (src, dst, class) triples)."""
        items = sorted(
            (links.items() if isinstance(links, dict) else (((s, d), c) for s, d, c in links)),
            key=lambda kv: (kv[0][1], kv[0][0]),
        )
        src: list[int] = []
        dst: list[int] = []
        cls: list[int] = []
        is_self: list[bool] = []
        starts: list[int] = []
        it = iter(items)
        pending = next(it, None)
        for i in range(n):
            starts.append(len(src))
            src.append(i)
            dst.append(i)
            cls.append(self_class)
            is_self.append(True)
            while pending is not None and pending[0][1] == i:
                (s, d), c = pending
                if s == d:
                    raise ValueError(f"self-loop ({s}, {d}) is not a link")
                src.append(s)
                dst.append(d)
                cls.append(c)
                is_self.append(False)
                pending = next(it, None)
        if pending is not None:
            raise ValueError(f"link {pending[0]} names a vehicle outside 0..{n - 1}")
        link_index = {
            (s, d): r for r, (s, d, f) in enumerate(zip(src, dst, is_self, strict=True)) if not f
        }
        return EdgeSet(
            n=n,
            src=np.asarray(src, dtype=np.intp),
            dst=np.asarray(dst, dtype=np.intp),
            delay_class=np.asarray(cls, dtype=np.intp),
            is_self=np.asarray(is_self, dtype=bool),
            starts=np.asarray(starts, dtype=np.intp),
            link_index=link_index,
        )

    def weights(self, edges: Sequence[tuple[int, int]]) -> np.ndarray:
        """Row weights a_ij (E,) for a topology given as (src, dst) pairs; self rows are 0."""
        w = np.zeros(self.rows)
        for e in edges:
            w[self.link_index[e]] = 1.0
        return w

    def degree(self, w: np.ndarray) -> np.ndarray:
        """In-degree Σ_j a_ij per receiver (n,) for row weights ``w``."""
        return np.add.reduceat(w, self.starts)
