"""Static checks of a scenario's graphs and delays, with stability verdicts
(``python -m gcs check``).

Two views, per channel (horizontal, floating unless ``pinning: all``; vertical, pinned to
z* unless ``pinning: none``), for every phase:

* **Fixed graph, uniform delay** (:mod:`gcs.core.margin`): the characteristic equation of
  the linearised loop gives the largest uniform delay it tolerates; the largest delay of
  the mission as a fraction of it decides the verdict. For a switching phase this is
  computed on the union of the cycle (every link always on), which is stiffer and more
  delay-sensitive than what the switching flies, so it is labelled *union graph only*.
* **Periodic switching** (a switching phase only): the sampled-data loop, delays held at
  their bounds h_m, each topology in force for its dwell, over one cycle; the spectral
  radius of that cycle's map (the disagreement's growth per cycle, the floating common
  position excluded) says whether it decays, and the delay scale at which the radius
  reaches 1 is the switching margin. This is the verdict of a switching phase. Each
  topology alone is also reported (spanning tree, its own margin).

Verdict: *unstable* when the largest delay is at or above the binding margin (or the
union of a cycle has no directed spanning tree), *marginal* from 80 % of it, else
*stable*. The mission's verdict is the worst phase's. For a switching phase that needs
two radii per channel (at the delays and at the delays / 80 %); ``check_scenario(sc,
critical_scale=False)`` (the mission loader's safety check) computes only those and skips
the bisection for the switching margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gcs.core.graph import has_spanning_tree, laplacian, laplacian_eigenvalues
from gcs.core.margin import _channel_plant, cycle_radius, uniform_delay_margin
from gcs.core.scenario import Scenario

MARGINAL_RATIO = 0.8
VERDICTS = ("stable", "marginal", "unstable")
SWITCH_SCALE_CAP = 2.0
"""The switching margin is searched up to this multiple of the delays (smaller delays
than 50 % of it are reported as "< 50 %")."""
MAX_STATE = 2500
"""Largest history state (2·n·slots, at the search cap) the switching analysis builds;
larger is skipped ("too large to analyse"), in both the full and the verdict-only check.
The map's dense eigenvalues cost ~10·D³ (26 s at D = 2500 on a 2-core machine); an
iterative estimate was rejected because the large fleets' leading eigenvalues cluster
within 1e-3 of 1 (docs/benchmarks.md, "Mission check")."""


def verdict_of(ratio: float) -> str:
    """stable below 80 % of the margin, marginal up to 100 %, unstable at or above it."""
    if math.isnan(ratio) or ratio >= 1.0:
        return "unstable"
    return "marginal" if ratio >= MARGINAL_RATIO else "stable"


def worst(verdicts) -> str:
    return max(verdicts, key=VERDICTS.index, default="stable")


@dataclass(frozen=True)
class ChannelMargin:
    name: str  # "horizontal" | "vertical"
    pinned: bool
    margin: float  # s
    ratio: float  # largest delay / margin


@dataclass(frozen=True)
class SwitchingChannel:
    name: str
    pinned: bool
    radius: float  # spectral radius per cycle at the mission's delays
    radius_marginal: float | None  # at the delays / MARGINAL_RATIO (None: r ≥ 1 already)
    critical_scale: float | None = None
    """Delays × this reach radius 1 (inf: beyond the search cap; None: not searched)."""

    @property
    def ratio(self) -> float | None:
        """Largest delay / switching margin (None when the critical scale was not searched)."""
        if self.critical_scale is None:
            return None
        return 1.0 / self.critical_scale if self.critical_scale > 0 else math.inf

    @property
    def verdict(self) -> str:
        """unstable: radius ≥ 1 at the mission's delays; marginal: ≥ 1 at the delays /
        MARGINAL_RATIO (the critical scale within 1/0.8); else stable. The same verdict as
        :func:`verdict_of` of the ratio, which is bracketed by those two radii."""
        if not self.radius < 1.0:
            return "unstable"
        assert self.radius_marginal is not None
        return "stable" if self.radius_marginal < 1.0 else "marginal"


@dataclass(frozen=True)
class PhaseCheck:
    """Checks of one phase's switching cycle."""

    start: float
    sequence: tuple[str, ...]
    dwell: float
    switching: bool
    graph_has_tree: dict[str, bool]
    union_has_tree: bool
    eigenvalues: np.ndarray
    union: tuple[ChannelMargin, ...]
    per_topology: dict[str, tuple[ChannelMargin, ...]] = field(default_factory=dict)
    cycle: tuple[SwitchingChannel, ...] = ()
    cycle_skipped: str = ""

    @property
    def margin_xy(self) -> float:
        return self.union[0].margin

    @property
    def margin_z(self) -> float:
        return self.union[1].margin

    @property
    def margin(self) -> float:
        return min(c.margin for c in self.union)

    @property
    def union_verdict(self) -> str:
        if not self.union_has_tree:
            return "unstable"
        return verdict_of(max(c.ratio for c in self.union))

    @property
    def switching_verdict(self) -> str | None:
        if not self.switching or not self.cycle:
            return None
        if not self.union_has_tree:
            return "unstable"
        return worst(c.verdict for c in self.cycle)

    @property
    def verdict(self) -> str:
        sw = self.switching_verdict
        return self.union_verdict if sw is None else sw

    @property
    def union_only(self) -> bool:
        """The verdict rests on the union graph alone although the phase switches."""
        return self.switching and self.switching_verdict is None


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
    def verdict(self) -> str:
        return worst(p.verdict for p in self.phases)

    @property
    def union_only(self) -> bool:
        return any(p.union_only for p in self.phases)

    @property
    def ok(self) -> bool:
        return self.verdict != "unstable"


def _channels(sc: Scenario):
    """((name, pinned), …) of the two channels under the mission's pinning."""
    return (
        ("horizontal", sc.pinning == "all"),
        ("vertical", sc.pinning in ("all", "altitude")),
    )


def _margins(sc: Scenario, edges, max_delay: float) -> tuple[ChannelMargin, ...]:
    g = sc.gains
    n = sc.n
    L = laplacian(n, edges)
    ev = np.linalg.eigvals(L)
    ev_pin = np.linalg.eigvals(L + np.eye(n))
    out = []
    for name, pinned in _channels(sc):
        m, _ = uniform_delay_margin(ev_pin if pinned else ev, g.k1, g.c, g.k3)
        out.append(ChannelMargin(name, pinned, m, max_delay / m if m > 0 else math.inf))
    return tuple(out)


def _cycle(sc: Scenario, names, dwell: float, scale: float):
    bounds = [c.bound * scale for c in sc.delay_classes]
    steps = max(1, round(dwell / sc.dt))
    cyc = []
    for nm in names:
        edges = [(a, b, bounds[sc.links[(a, b)]]) for a, b in sc.topologies[nm].edges]
        cyc.append((edges, steps))
    return cyc, bounds[sc.self_delay]


def _state_size(sc: Scenario, scale: float) -> int:
    h = max(c.bound for c in sc.delay_classes) * scale
    return 2 * sc.n * max(2, math.ceil(h / sc.dt - 1e-12) + 1)


def switching_channels(
    sc: Scenario, names, dwell: float, critical_scale: bool = True
) -> tuple[SwitchingChannel, ...]:
    """Spectral radius per cycle, per channel, at the mission's delays and at the delays /
    MARGINAL_RATIO (the verdict: 2 radii, 1 when the first is ≥ 1), and with
    ``critical_scale`` the delay scale at which the radius reaches 1 (a bisection, up to 7
    more radii: the report's switching margin)."""
    g = sc.gains
    ap = sc.autopilot
    gains = (g.k1, g.c, g.k3)
    out = []
    for name, pinned in _channels(sc):
        plant = _channel_plant(
            "xy" if name == "horizontal" else "z", sc.dt, ap.tau_v, ap.tau_z, ap.tau_zdot
        )

        def radius(scale: float, _plant=plant, _pinned=pinned) -> float:
            cyc, self_age = _cycle(sc, names, dwell, scale)
            return cycle_radius(sc.n, cyc, self_age, gains, _pinned, _plant, sc.dt)

        r1 = radius(1.0)
        r_marg = None if not r1 < 1.0 else radius(1.0 / MARGINAL_RATIO)
        if not critical_scale:
            out.append(SwitchingChannel(name, pinned, r1, r_marg))
            continue
        if r_marg is None:
            if radius(0.0) >= 1.0:  # unstable even without delay
                out.append(SwitchingChannel(name, pinned, r1, r_marg, 0.0))
                continue
            lo, hi = 0.0, 1.0
        elif r_marg >= 1.0:
            lo, hi = 1.0, 1.0 / MARGINAL_RATIO
        elif radius(SWITCH_SCALE_CAP) < 1.0:
            out.append(SwitchingChannel(name, pinned, r1, r_marg, math.inf))
            continue
        else:
            lo, hi = 1.0 / MARGINAL_RATIO, SWITCH_SCALE_CAP
        for _ in range(6):
            mid = 0.5 * (lo + hi)
            if radius(mid) < 1.0:
                lo = mid
            else:
                hi = mid
        out.append(SwitchingChannel(name, pinned, r1, r_marg, 0.5 * (lo + hi)))
    return tuple(out)


def check_scenario(sc: Scenario, *, critical_scale: bool = True) -> CheckReport:
    """Spanning trees, Laplacian eigenvalues, margins and verdicts of every phase.

    ``critical_scale=False`` skips the search of each switching channel's critical delay
    scale (the switching margin ``gcs check`` prints) and computes only the two radii the
    verdict needs; the verdicts, and which phases are analysed, are the same."""
    n = sc.n
    max_delay = max(c.bound for c in sc.delay_classes)
    checks = []
    for ph in sc.phases:
        sw = ph.switching
        names = sw.sequence
        edges = sorted({e for nm in names for e in sc.topologies[nm].edges})
        ev = laplacian_eigenvalues(n, edges)
        ev = np.where(np.abs(ev) < 1e-9, 0.0, ev)
        switching = len(names) > 1 and not sw.union
        per_topo = {}
        cycle: tuple[SwitchingChannel, ...] = ()
        skipped = ""
        union_tree = has_spanning_tree(n, edges)
        if switching:
            for nm in names:
                if has_spanning_tree(n, sc.topologies[nm].edges):
                    per_topo[nm] = _margins(sc, sc.topologies[nm].edges, max_delay)
            size = _state_size(sc, SWITCH_SCALE_CAP)
            if not union_tree:
                skipped = "the union has no directed spanning tree"
            elif size > MAX_STATE:
                skipped = f"too large to analyse ({size} states > {MAX_STATE})"
            else:
                cycle = switching_channels(sc, names, sw.dwell, critical_scale)
        checks.append(
            PhaseCheck(
                start=ph.start,
                sequence=names,
                dwell=sw.dwell,
                switching=switching,
                graph_has_tree={nm: has_spanning_tree(n, sc.topologies[nm].edges) for nm in names},
                union_has_tree=union_tree,
                eigenvalues=ev,
                union=_margins(sc, edges, max_delay),
                per_topology=per_topo,
                cycle=cycle,
                cycle_skipped=skipped,
            )
        )
    bounds = {c.name: (c.bound, c.derivative_bound) for c in sc.delay_classes}
    return CheckReport(tuple(checks), max_delay, bounds)


def _pct(ratio: float) -> str:
    return "inf" if not math.isfinite(ratio) else f"{100 * ratio:.1f} %"


def _channel_line(c: ChannelMargin, max_delay: float) -> str:
    how = (
        "pinned to z*"
        if c.name == "vertical" and c.pinned
        else ("pinned" if c.pinned else "floating")
    )
    return (
        f"{c.name} ({how}): margin {c.margin:.4f} s, largest delay {max_delay:.4g} s = "
        f"{_pct(c.ratio)} of it"
    )


def format_report(sc: Scenario, rep: CheckReport) -> str:
    """Human-readable report; the last line is ``verdict: stable|marginal|unstable``."""
    lines = [f"mission {sc.name} ({sc.source}): {sc.n} vehicles"]
    for p in rep.phases:
        how = f" (dwell {p.dwell:g} s)" if p.switching else ""
        lines.append(f"phase from t = {p.start:g} s: switching {' -> '.join(p.sequence)}{how}")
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
        label = "union graph, every link always on" if p.switching else "fixed graph"
        lines.append(f"  {label}, uniform delay:")
        for c in p.union:
            lines.append("    " + _channel_line(c, rep.max_delay))
        tag = " (union graph only)" if p.switching else ""
        lines.append(f"    verdict{tag}: {p.union_verdict}")
        if p.switching:
            lines.append("  each topology alone:")
            for nm in p.sequence:
                if nm in p.per_topology:
                    ms = p.per_topology[nm]
                    parts = "; ".join(f"{c.name} {c.margin:.4f} s ({_pct(c.ratio)})" for c in ms)
                    v = verdict_of(max(c.ratio for c in ms))
                    lines.append(f"    {nm}: margin {parts}: {v} alone")
                else:
                    lines.append(f"    {nm}: no directed spanning tree: does not converge alone")
            lines.append(
                f"  periodic switching (dwell-time view): dwell {p.dwell:g} s per topology, "
                "delays held at their bounds, sampled-data loop over one cycle:"
            )
            if p.cycle_skipped:
                lines.append(f"    not analysed: {p.cycle_skipped}")
            for c in p.cycle:
                if c.critical_scale is None:
                    at = f"{c.radius_marginal:.6f}" if c.radius_marginal is not None else "-"
                    lines.append(
                        f"    {c.name}: spectral radius {c.radius:.6f} per cycle, {at} at the "
                        f"delays / {MARGINAL_RATIO:g} (switching margin not searched)"
                    )
                    continue
                grow = (
                    f"x{c.critical_scale:.3g}"
                    if math.isfinite(c.critical_scale)
                    else f"more than x{SWITCH_SCALE_CAP:g}"
                )
                frac = (
                    _pct(c.ratio)
                    if math.isfinite(c.critical_scale)
                    else f"< {100 / SWITCH_SCALE_CAP:.0f} %"
                )
                lines.append(
                    f"    {c.name}: spectral radius {c.radius:.6f} per cycle; the delays can "
                    f"grow {grow} (largest delay = {frac} of the switching margin)"
                )
            if p.switching_verdict is not None:
                lines.append(f"    verdict (periodic switching): {p.switching_verdict}")
    lines.append("delay classes (h_m = bound, d_m = derivative bound):")
    for name, (h, d) in rep.delay_bounds.items():
        lines.append(f"  {name}: h = {h:.4g} s, d = {d:.4g}")
    lines.append(
        f"largest delay {rep.max_delay:.4g} s = {100 * rep.ratio:.1f} % of the margin "
        f"{rep.margin:.4f} s"
    )
    if not all(p.union_has_tree for p in rep.phases):
        lines.append("WARNING: a switching cycle's union has no directed spanning tree")
    tag = " (union graph only)" if rep.union_only else ""
    lines.append(f"verdict{tag}: {rep.verdict}")
    return "\n".join(lines)
