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
        """Build from links ``{(src, dst): delay_class}`` (or (src, dst, class) triples).

        Whole-array: one stable sort by (dst, src) and the rows placed by receiver
        (a fleet of 10 000 with 36 665 links in ~30 ms instead of ~0.8 s of Python)."""
        if isinstance(links, dict):
            m = len(links)
            s_in = np.fromiter((k[0] for k in links), dtype=np.intp, count=m)
            d_in = np.fromiter((k[1] for k in links), dtype=np.intp, count=m)
            c_in = np.fromiter(links.values(), dtype=np.intp, count=m)
        else:
            trip = np.asarray(list(links), dtype=np.intp).reshape(-1, 3)
            s_in, d_in, c_in = trip[:, 0], trip[:, 1], trip[:, 2]
        order = np.lexsort((s_in, d_in))  # stable: by dst, then src, then input order
        s, d, c = s_in[order], d_in[order], c_in[order]
        inside = (d >= 0) & (d < n)
        if s.size and not inside[0]:  # sorted first: a negative dst
            raise ValueError(f"link {(int(s[0]), int(d[0]))} names a vehicle outside 0..{n - 1}")
        loops = np.flatnonzero((s == d) & inside)
        if loops.size:
            k = loops[0]
            raise ValueError(f"self-loop ({int(s[k])}, {int(d[k])}) is not a link")
        if not inside.all():
            k = int(np.argmin(inside))
            raise ValueError(f"link {(int(s[k]), int(d[k]))} names a vehicle outside 0..{n - 1}")
        counts = np.bincount(d, minlength=n)
        before = np.cumsum(counts) - counts  # links of the receivers before each
        starts = (np.arange(n) + before).astype(np.intp)
        rows = n + s.size
        pos = starts[d] + 1 + (np.arange(s.size) - before[d])  # after the receiver's self row
        src = np.empty(rows, dtype=np.intp)
        dst = np.empty(rows, dtype=np.intp)
        cls = np.empty(rows, dtype=np.intp)
        is_self = np.zeros(rows, dtype=bool)
        src[starts] = dst[starts] = np.arange(n)
        cls[starts] = self_class
        is_self[starts] = True
        src[pos], dst[pos], cls[pos] = s, d, c
        link_index = dict(zip(zip(s.tolist(), d.tolist(), strict=True), pos.tolist(), strict=True))
        return EdgeSet(
            n=n,
            src=src,
            dst=dst,
            delay_class=cls,
            is_self=is_self,
            starts=starts,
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
