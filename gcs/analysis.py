"""Static checks of a scenario's graphs and delays (``python -m gcs check``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.core.graph import has_spanning_tree, laplacian, laplacian_eigenvalues
from gcs.core.margin import uniform_delay_margin
from gcs.scenario import Scenario

WARN_RATIO = 0.5


@dataclass(frozen=True)
class PhaseCheck:
    """Checks of one phase's switching cycle."""

    start: float
    sequence: tuple[str, ...]
    graph_has_tree: dict[str, bool]
    union_has_tree: bool
    eigenvalues: np.ndarray
    margin_xy: float
    margin_z: float

    @property
    def margin(self) -> float:
        return min(self.margin_xy, self.margin_z)


@dataclass(frozen=True)
class CheckReport:
    phases: tuple[PhaseCheck, ...]
    max_delay: float
    delay_bounds: dict[str, tuple[float, float]]  # class -> (h_m, d_m)

    @property
    def margin(self) -> float:
        return min(p.margin for p in self.phases)

    @property
    def ratio(self) -> float:
        return self.max_delay / self.margin if self.margin > 0 else float("inf")

    @property
    def ok(self) -> bool:
        return all(p.union_has_tree for p in self.phases) and self.ratio <= WARN_RATIO


def check_scenario(sc: Scenario) -> CheckReport:
    """Spanning trees, Laplacian eigenvalues of each cycle's union, uniform-delay margins.

    The margin uses the union graph of the cycle (what the switching averages towards is
    L/len(sequence); the union is the stiffer, more delay-sensitive bound). Pinned
    channels use L + I (b_i = 1), floating ones L (docs/paper.md S4).
    """
    g = sc.gains
    n = sc.n
    checks = []
    for ph in sc.phases:
        names = ph.switching.sequence
        edges = sorted({e for nm in names for e in sc.topologies[nm].edges})
        L = laplacian(n, edges)
        ev = laplacian_eigenvalues(n, edges)
        ev = np.where(np.abs(ev) < 1e-9, 0.0, ev)
        ev_pin = np.linalg.eigvals(L + np.eye(n))
        xy_pinned = sc.pinning == "all"
        z_pinned = sc.pinning in ("all", "altitude")
        m_xy, _ = uniform_delay_margin(ev_pin if xy_pinned else ev, g.k1, g.c, g.k3)
        m_z, _ = uniform_delay_margin(ev_pin if z_pinned else ev, g.k1, g.c, g.k3)
        checks.append(
            PhaseCheck(
                start=ph.start,
                sequence=names,
                graph_has_tree={nm: has_spanning_tree(n, sc.topologies[nm].edges) for nm in names},
                union_has_tree=has_spanning_tree(n, edges),
                eigenvalues=ev,
                margin_xy=m_xy,
                margin_z=m_z,
            )
        )
    bounds = {c.name: (c.bound, c.derivative_bound) for c in sc.delay_classes}
    return CheckReport(tuple(checks), max(b for b, _ in bounds.values()), bounds)


def format_report(sc: Scenario, rep: CheckReport) -> str:
    """Human-readable report; the last line says OK or WARNING."""
    lines = [f"mission {sc.name} ({sc.source}): {sc.n} vehicles"]
    for p in rep.phases:
        lines.append(f"phase from t = {p.start:g} s: switching {' -> '.join(p.sequence)}")
        for nm, tree in p.graph_has_tree.items():
            lines.append(f"  {nm}: {'has' if tree else 'no'} directed spanning tree")
        verdict = "has" if p.union_has_tree else "does NOT have"
        lines.append(f"  union over a cycle {verdict} a directed spanning tree")
        ev = ", ".join(
            f"{z.real:.4g}" if abs(np.imag(z)) < 1e-12 else f"{z.real:.4g}{z.imag:+.4g}j"
            for z in p.eigenvalues
        )
        lines.append(f"  Laplacian eigenvalues of the union: {ev}")
        lines.append(
            f"  uniform-delay margin: {p.margin:.4f} s "
            f"(horizontal {p.margin_xy:.4f} s, vertical {p.margin_z:.4f} s)"
        )
    lines.append("delay classes (h_m = bound, d_m = derivative bound):")
    for name, (h, d) in rep.delay_bounds.items():
        lines.append(f"  {name}: h = {h:.4g} s, d = {d:.4g}")
    lines.append(
        f"largest delay {rep.max_delay:.4g} s = {100 * rep.ratio:.1f} % of the margin "
        f"{rep.margin:.4f} s"
    )
    problems = []
    if not all(p.union_has_tree for p in rep.phases):
        problems.append("a switching cycle's union has no directed spanning tree")
    if rep.ratio > WARN_RATIO:
        problems.append(f"the largest delay exceeds {100 * WARN_RATIO:.0f} % of the margin")
    lines.append("WARNING: " + "; ".join(problems) if problems else "OK")
    return "\n".join(lines)
