"""Timing-robust feasibility: setpoints that keep every limit when they take effect a
step early or late, or are held for two steps (issue 9.2; the formation service's option).

Over a network the reference r_k computed for control step k (from the predicted state
x_k) may reach the autopilot a step before or after t_k, and may stay in force for a
second step when r_{k+1} is late. The start states from which r_k can be applied are

* x_k, on time;
* x_{k−1} = Φ⁻¹(x_k − Γ r_{k−1}), one step early (the state the previous reference
  r_{k−1} started from, recovered by stepping the model back);
* Φ x_k + Γ r_{k−1}, one step late (the vehicle held r_{k−1} over step k);

and from each, r_k may be held a second step. The timing-robust admissible set is the
intersection over these six transitions of the five limits (speed, tangential
acceleration, heading rate, climb rate, climb acceleration) on the realised state of
the Eq. 5 model (``gcs.core.model``).

* **Vertical** (z_c): every transition's ż and z̈ are affine in z_c, so the set is an
  interval, computed exactly; the command is the nearest point of it.
* **Horizontal** (v_c): the set is the on-time polar rectangle (speeds × headings of the
  predicted next velocity, :func:`gcs.core.projection.project_polar`) shrunk until every
  transition is inside its limits: each round measures the worst excess of every bound
  over the six transitions and moves that bound to the current point minus the excess
  (the transitions move with the on-time point at a rate ≥ 1, so this converges in a few
  rounds, from outside to inside).
  The result is inside the on-time rectangle, so it is never worse on time.

When the intersection is empty (a state outside its band returning at the largest rate,
or limits too tight for a step of timing slip, e.g. a climb acceleration band narrower
than what one step of climb moves the Eq. 5 altitude loop: at ż = 30 m/s and τ_z = 0.3 s
one step of slip moves z̈ by about ż·Δt/τ_z = 1 m/s²) that vehicle's channel falls back
to the plain on-time projection (the law then flies exactly as without the option);
those vehicle-steps are counted as ``fallbacks``.

Cost (issue 12): with the service's 20 steps of slip a vehicle has some 1000 transitions.
Each round evaluates only the vehicles still violating a bound, a heading angle only where
a cross-product test cannot rule out an excess, and with the numba kernels a compiled scan
selects the few starts numpy must evaluate; the results are those of evaluating every
transition every round, to the bit (``tests/test_robust_equivalence.py`` keeps that
implementation as its reference; figures in docs/benchmarks.md). With numba the
shrinking rounds run in one compiled call with numpy's complex arithmetic reproduced
where a probe finds it numpy's to the bit (:func:`_rounds_fused`), else in five compiled
calls a round around numpy's (:class:`_Rounds`); ``tests/test_rounds_jit.py`` keeps the
numpy rounds as their oracle. The hold-safe search (:func:`robust_horizontal_held`) runs,
with numba, as one compiled search per vehicle (:mod:`gcs.core.kernels.held`), with the
same results; it tries first the grid point where the segment leaves the speed band (what
stops ~60 % of the searching vehicles after a topology switch) and then runs its
rounds from the top.
"""

from __future__ import annotations

import math

import numpy as np

from gcs.core.climbrate import robust_climb
from gcs.core.holdsafe import HELD_TOL, held_breaks
from gcs.core.kernels import Kernels, select
from gcs.core.model import discretise
from gcs.core.projection import TWO_PI, project_polar, rate_band

MIN_SPEED_FOR_HEADING = 0.1
"""m/s: below this, heading (and heading rate) is undefined, as in the metrics."""

ROUNDS = 8


def _apply(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    return x @ M if M.ndim == 2 else np.einsum("ni,nij->nj", x, M)


def timing_starts(
    state: np.ndarray, prev_refs: np.ndarray, disc, slack: int = 1, extra=None, out=None
) -> np.ndarray:
    """(1 + 2·slack [+ m], n, 6) start states: x_k; x_{k−1}, …, x_{k−slack} (each recovered
    by stepping the model back under the reference then in force); and x_k held under
    r_{k−1} for 1 … slack steps (the reference arriving late); then ``extra`` (m, n, 6),
    if given (written into the same array, not concatenated after it). ``out``: a float
    array of that shape to write them into (and return) instead of a new one.

    ``disc`` is a ``gcs.core.model.Discretisation``; ``prev_refs`` the references in
    force during the previous steps, (n, 3) for r_{k−1} or (m, n, 3) newest first (the
    oldest one repeats when m < slack).
    """
    phi_t, gam_t, inv_t = _maps(disc)
    prev = np.asarray(prev_refs, dtype=float)
    if prev.ndim == 2:
        prev = prev[None]
    m = 0 if extra is None else len(extra)
    if out is None:
        out = np.empty((1 + 2 * slack + m, *np.shape(state)), dtype=np.result_type(state, float))
    out[0] = state
    x = state
    if phi_t.ndim == 2 and slack and out.dtype == np.float64 and state.dtype == np.float64:
        # one airframe: the same products, with the drives r Γ of every previous step in
        # one stacked matmul (each slice is the 2-D product, as BLAS computes it alone)
        # and every step written in place (20 steps each way at Δt 0.01 s)
        drive = prev[:slack] @ gam_t
        last = len(drive) - 1
        tmp = np.empty(np.shape(state))
        for j in range(slack):
            np.subtract(x, drive[min(j, last)], out=tmp)
            x = np.matmul(tmp, inv_t, out=out[1 + j])
        x = state
        for j in range(slack):
            x = np.add(np.matmul(x, phi_t, out=tmp), drive[0], out=out[1 + slack + j])
    else:
        for j in range(slack):
            x = _apply(x - _apply(prev[min(j, len(prev) - 1)], gam_t), inv_t)
            out[1 + j] = x
        x = state
        forced = _apply(prev[0], gam_t)
        for j in range(slack):
            x = _apply(x, phi_t) + forced
            out[1 + slack + j] = x
    if m:
        out[1 + 2 * slack :] = extra
    return out


_INVERSES: dict[int, tuple[object, np.ndarray]] = {}


def _maps(disc):
    """(Φᵀ, Γᵀ, Φ⁻ᵀ) of a discretisation, shared (6, 6) or per vehicle (n, 6, 6)."""
    phi_t, gam_t = disc.shared if disc.shared is not None else (disc.phi_t, disc.gam_t)
    got = _INVERSES.get(id(disc))
    if got is None or got[0] is not disc:
        if len(_INVERSES) > 64:
            _INVERSES.clear()
        got = _INVERSES[id(disc)] = (disc, np.linalg.inv(phi_t))
    return phi_t, gam_t, got[1]


def robust_vertical(
    starts: np.ndarray, zc: np.ndarray, lim, disc, dt: float, hold: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest z_c (n,) to ``zc`` that keeps ż and z̈ of every transition in bounds:
    from each start (:func:`timing_starts`), r_k held for 1 … ``hold`` steps.

    Returns (z_c', changed, fallback) masks (n,). The first step from each start uses
    :func:`rate_band` (a climb rate outside its band returns at the largest rate); later
    held steps keep their rate limits and the band widened to include the on-time start
    value (they cannot do better than the first step).
    """
    phi = disc.phi  # (n, 2, 2) propagates (z − z_c, ż)
    z, zd = starts[..., 2], starts[..., 5]  # (S, n)
    band_lo = np.minimum(lim.zdot_min, zd[0])
    band_hi = np.maximum(lim.zdot_max, zd[0])
    lows, highs = [], []
    P = np.broadcast_to(np.eye(2), phi.shape)
    a_prev = zd
    b_prev = np.zeros_like(zd)
    for m in range(1, hold + 1):
        P = phi @ P
        # ż after m held steps: α + β z_c, with β > 0 (the altitude loop's gain)
        a_m = P[:, 1, 0] * z + P[:, 1, 1] * zd
        b_m = np.broadcast_to(-P[:, 1, 0], a_m.shape)
        if m == 1:
            lo1, hi1 = rate_band(zd, lim.zdot_min, lim.zdot_max, lim.zddot_min, lim.zddot_max, dt)
            lows.append((lo1 - a_m) / b_m)
            highs.append((hi1 - a_m) / b_m)
        else:
            da, db = a_m - a_prev, b_m - b_prev
            lows += [(lim.zddot_min * dt - da) / db, (band_lo - a_m) / b_m]
            highs += [(lim.zddot_max * dt - da) / db, (band_hi - a_m) / b_m]
        a_prev, b_prev = a_m, b_m
    lows = np.concatenate(lows)
    highs = np.concatenate(highs)
    on_lo, on_hi = lows[0], highs[0]
    lo_all, hi_all = lows.max(axis=0), highs.min(axis=0)
    empty = lo_all > hi_all
    if empty.any():  # an empty robust set: the on-time interval
        lo_all = np.where(empty, on_lo, lo_all)
        hi_all = np.where(empty, on_hi, hi_all)
    out = np.minimum(np.maximum(zc, lo_all), hi_all)
    return out, out != zc, empty


ELIDE_BYTES = 256 * 1024
"""numpy evaluates ``a * b.conj()`` in place in the temporary ``b.conj()`` when it has at
least this many bytes (temporary elision), as ``multiply(b.conj(), a)``: the operands
swapped. Its complex multiply fuses one product of each part into an FMA, so the swap
changes the last bits of end·conj(start) (in a probe of 38 640 products of nearly
parallel velocities, 99 % differed). What the plain evaluation computed therefore depends
on the size of the array it was computed on (every vehicle's transitions at once);
:func:`_conj_product` reproduces that for any subset."""


def _elision_swaps() -> bool:
    """Whether this numpy computes a large ``a * b.conj()`` as ``multiply(b.conj(), a)``
    (a probe on one array at the threshold, with products that cancel)."""
    k = ELIDE_BYTES // 16
    x = np.linspace(1.0, 2.0, k) * (1.0 + 1.0j) * 33.3
    y = x * (1.0 + 1e-3j) + 1e-7
    got = x * y.conj()
    swapped = np.multiply(y.conj(), x)
    return bool(
        np.array_equal(got, swapped) and not np.array_equal(swapped, np.multiply(x, y.conj()))
    )


_SWAPS = _elision_swaps()


def _conj_product(a: np.ndarray, b: np.ndarray, ref_bytes: int) -> np.ndarray:
    """``a * b.conj()`` as numpy computes it for an array of ``ref_bytes`` bytes (see
    :data:`ELIDE_BYTES`), whatever the size of ``a``. Into a new array: a product written
    over one of its operands takes other code paths for one-element arrays."""
    if _SWAPS and ref_bytes >= ELIDE_BYTES:
        return np.multiply(b.conj(), a)
    return np.multiply(a, b.conj())


_TO_COMPLEX = np.array([1.0, 1.0j])


def _velocities_matmul(starts: np.ndarray) -> np.ndarray:
    """The starts' horizontal velocities (S, n) complex, as the plain code computes them."""
    return starts[..., 3:5] @ _TO_COMPLEX


def _velocities_direct(starts: np.ndarray) -> np.ndarray:
    """:func:`_velocities_matmul` without the product where every component is finite:
    (v_x + 0.0) + (v_y + 0.0)·j (adding 0.0 makes a −0.0 +0.0, as the product's sums
    do); the product itself otherwise (its NaN and infinite parts depend on the array's
    shape). A third of the product's cost at n = 1000 (0.23 ms of the tick)."""
    out = np.empty(starts.shape[:-1], dtype=complex)
    np.add(starts[..., 3], 0.0, out=out.real)
    np.add(starts[..., 4], 0.0, out=out.imag)
    if not np.isfinite(out).all():
        return _velocities_matmul(starts)
    return out


def _direct_is_exact() -> bool:
    """Whether this numpy's product gives :func:`_velocities_direct`'s bits (a probe on
    every pair of signed zeros, subnormal, small and large components, in arrays of
    several sizes)."""
    vals = np.array([0.0, -0.0, 1.5, -2.5, 5e-324, -3e-310, 1e-300, 1e308, -1e308])
    x, y = (a.ravel() for a in np.meshgrid(vals, vals))
    for n in (1, 3, 64):
        st = np.zeros((x.size, n, 6))
        st[..., 3] = x[:, None]
        st[..., 4] = y[:, None]
        want = _velocities_matmul(st)
        got = _velocities_direct(st)
        if got.shape != want.shape or got.tobytes() != want.tobytes():
            return False
    return True


_velocities = _velocities_direct if _direct_is_exact() else _velocities_matmul


def _start_velocities(starts: np.ndarray, jit):
    """(sv (S, n) complex, parts): :func:`_velocities` of the starts and, with the
    compiled kernels, their real and imaginary parts (S, n) and (n, S) (what
    :class:`_Transitions` and the compiled scans take), all in one compiled pass
    (``jit.start_velocities``, the same bits as :func:`_velocities_direct`) where that
    applies: the direct sum exact on this numpy, a C-contiguous float array, every
    component finite. ``parts`` is None otherwise (numpy computes them then)."""
    if (
        jit is None
        or _velocities is not _velocities_direct
        or starts.dtype != np.float64
        or not starts.flags.c_contiguous
    ):
        return _velocities(starts), None
    S, n = starts.shape[:2]
    sv = np.empty((S, n), dtype=complex)
    parts = (np.empty((S, n)), np.empty((S, n)), np.empty((n, S)), np.empty((n, S)))
    if not jit.start_velocities(starts, sv, *parts):
        return _velocities_matmul(starts), None
    return sv, parts


SPEED_TOL = 1e-12
"""Relative margin of the compiled pre-test on the speed and acceleration bounds (of the
speeds and the speed change a step may make): its speeds (sqrt of the sum of squares)
are within an ulp or two of numpy's, so every transition whose numpy excess is positive
is flagged."""

HEADING_TOL = 1e-12
"""Relative margin of the heading pre-test (:class:`_Transitions`): a transition whose
turn is below a heading bound by more than this (times |start|·|end|, in the cross
product) cannot exceed it, so its angle is not computed. Rounding moves the computed
cross product by a few 1e-16 of that scale and the computed angle by a few ulp, so every
transition whose computed angle exceeds a bound passes the pre-test."""


class _Transitions:
    """The transitions of a fleet's starts (S, n) under references v_c, evaluated for any
    subset of its vehicles: each start held 1 … ``hold`` steps (``hold`` transitions a
    start, S·hold a vehicle).

    What the rounds and the bisection evaluate again and again is computed once here:
    the starts' speeds and their rate bands (the first step of every start does not
    depend on v_c). Every value is computed by the same numpy operations, element by
    element, as the plain evaluation (start and end velocities, ``np.abs`` of both, the
    rate bands, ``np.angle`` of end·conj(start)), so the worst excesses are the same to
    the bit; only which elements are computed differs: the heading angle only where a
    cheap cross-product test (with a margin, :data:`HEADING_TOL`) cannot rule out an
    excess, and nothing for vehicles not asked for.
    """

    def __init__(
        self, sv: np.ndarray, e: np.ndarray, lim, dt: float, hold: int, jit=None, parts=None
    ) -> None:
        self.sv = sv
        self.e = e
        self.jit = jit
        self.lim = lim
        self.dt = dt
        self.hold = hold
        self.s0 = np.abs(sv)
        self._band0: tuple[np.ndarray, np.ndarray] | None = None
        b_hi = lim.omega_max * dt
        b_lo = lim.omega_min * dt
        # the pre-test is a superset of "angle above b_hi" for 0 ≤ b_hi < π, of "below
        # b_lo" for −π < b_lo ≤ 0; other bounds take the plain test
        self.pre_hi = (math.cos(b_hi), math.sin(b_hi)) if 0.0 <= b_hi < math.pi else None
        self.pre_lo = (math.cos(b_lo), math.sin(b_lo)) if -math.pi < b_lo <= 0.0 else None
        self._e_c = np.ascontiguousarray(e, dtype=float)
        self._sv_t: tuple[np.ndarray, np.ndarray] | None = None  # (n, S) parts, if given
        if jit is not None and parts is not None:  # from _start_velocities
            self._sv_re, self._sv_im = parts[0], parts[1]
            self._sv_t = (parts[2], parts[3])
        elif jit is not None:
            self._sv_re = np.ascontiguousarray(sv.real)
            self._sv_im = np.ascontiguousarray(sv.imag)

    @property
    def band0(self) -> tuple[np.ndarray, np.ndarray]:
        """The starts' rate bands (S, n) (lo, hi), computed on first use: the compiled
        pre-test's path never needs them for every start."""
        if self._band0 is None:
            lim = self.lim
            self._band0 = rate_band(self.s0, lim.v_min, lim.v_max, lim.a_min, lim.a_max, self.dt)
        return self._band0

    def excess(self, rows: np.ndarray | None, vc: np.ndarray):
        """Worst excess of every bound over the transitions of vehicles ``rows`` (index
        array; None: all) under v_c (complex (k,)): four (k,) arrays (speed above, below,
        heading above, below), each a value ≤ 0 (or −inf, or NaN) where no transition
        exceeds that bound, else the exact worst excess."""
        if self.jit is not None:
            return self._excess_jit(rows, vc)
        lim, dt, hold = self.lim, self.dt, self.hold
        if rows is None:
            sv, e, s_first = self.sv, self.e, self.s0
            lo0, hi0 = self.band0
        else:
            sv, e, s_first = self.sv[:, rows], self.e[rows], self.s0[:, rows]
            lo0, hi0 = self.band0[0][:, rows], self.band0[1][:, rows]
        S, k = sv.shape
        seq = np.empty((hold + 1, S, k), dtype=complex)
        seq[0] = sv
        forced = (1.0 - e) * vc
        for m in range(1, hold + 1):
            np.add(e * seq[m - 1], forced, out=seq[m])
        start, end = seq[:-1], seq[1:]
        sp = np.empty((hold + 1, S, k))
        sp[0] = s_first
        np.abs(end, out=sp[1:])
        s0, s1 = sp[:-1], sp[1:]
        lo = np.empty((hold, S, k))
        hi = np.empty((hold, S, k))
        lo[0], hi[0] = lo0, hi0
        if hold > 1:
            lo[1:], hi[1:] = rate_band(s0[1:], lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
        over = (s1 - hi).max(axis=(0, 1))
        under = (lo - s1).max(axis=(0, 1))
        moving = (s0 > MIN_SPEED_FOR_HEADING) & (s1 > MIN_SPEED_FOR_HEADING)
        # the plain evaluation's product, computed over all S·hold·n transitions at once
        z = _conj_product(end, start, 16 * start.shape[0] * S * self.sv.shape[1])
        if self.pre_hi is None or self.pre_lo is None:
            d = np.angle(z)
            h_over = np.where(moving, d - lim.omega_max * dt, -np.inf).max(axis=(0, 1))
            h_under = np.where(moving, lim.omega_min * dt - d, -np.inf).max(axis=(0, 1))
            return over, under, h_over, h_under
        x, y = z.real, z.imag
        thr = s0 * s1
        thr *= -HEADING_TOL
        c_hi, s_hi = self.pre_hi
        c_lo, s_lo = self.pre_lo
        # sin(angle − b)·|z| > −tol·|z| (above b_hi); sin(b − angle)·|z| (below b_lo)
        cand_hi = ~(y * c_hi - x * s_hi <= thr)
        cand_hi &= moving
        cand_lo = ~(x * s_lo - y * c_lo <= thr)
        cand_lo &= moving
        h_over = self._worst(z, cand_hi, k, lim.omega_max * dt, True)
        h_under = self._worst(z, cand_lo, k, lim.omega_min * dt, False)
        return over, under, h_over, h_under

    def _excess_jit(self, rows: np.ndarray | None, vc: np.ndarray):
        """:meth:`excess` with the compiled pre-test (``kernels.jit.robust_scan``): it
        flags the starts of each vehicle that can have a transition exceeding a bound;
        numpy evaluates every transition of the flagged starts exactly as the plain code
        does, and a vehicle's worst excess, when positive, is one of them."""
        lim, dt, hold, sv = self.lim, self.dt, self.hold, self.sv
        n_all = sv.shape[1]
        if rows is None:
            idx, e, re, im = np.arange(n_all), self._e_c, self._sv_re, self._sv_im
        else:
            idx, e, re, im = rows, self._e_c[rows], self._sv_re[:, rows], self._sv_im[:, rows]
        forced = (1.0 - self.e[idx]) * vc
        k = idx.size
        flags = np.empty((sv.shape[0], k), dtype=np.uint8)
        heading = self.pre_hi is not None and self.pre_lo is not None
        c_hi, s_hi = self.pre_hi if heading else (1.0, 0.0)
        c_lo, s_lo = self.pre_lo if heading else (1.0, 0.0)
        j_idx, r_idx = self.jit.robust_scan(
            re, im, e, np.ascontiguousarray(forced.real), np.ascontiguousarray(forced.imag),
            hold, float(lim.v_min), float(lim.v_max), float(lim.a_min * dt),
            float(lim.a_max * dt), MIN_SPEED_FOR_HEADING, SPEED_TOL, heading, c_hi, s_hi,
            c_lo, s_lo, float(lim.omega_max * dt), float(lim.omega_min * dt), HEADING_TOL,
            flags,
        )  # fmt: skip
        if not r_idx.size:
            return tuple(np.full(k, -np.inf) for _ in range(4))
        cols = idx[r_idx]
        seq = np.empty((hold + 1, r_idx.size), dtype=complex)
        seq[0] = sv[j_idx, cols]
        e_p = self.e[cols]
        f_p = forced[r_idx]
        for m in range(1, hold + 1):
            np.add(e_p * seq[m - 1], f_p, out=seq[m])
        start, end = seq[:-1], seq[1:]
        sp = np.empty((hold + 1, r_idx.size))
        sp[0] = self.s0[j_idx, cols]
        np.abs(end, out=sp[1:])
        d = np.angle(_conj_product(end, start, 16 * hold * sv.shape[0] * n_all))
        # the rate bands, the excesses and their maxima per vehicle (what numpy did in
        # some 25 calls, the same values: jit.excess_max)
        out = np.empty((4, k))
        self.jit.excess_max(
            sp, d, r_idx, float(lim.v_min), float(lim.v_max), float(lim.a_min * dt),
            float(lim.a_max * dt), MIN_SPEED_FOR_HEADING, float(lim.omega_max * dt),
            float(lim.omega_min * dt), out,
        )  # fmt: skip
        return out[0], out[1], out[2], out[3]

    @staticmethod
    def _worst(z, cand, k: int, bound: float, above: bool) -> np.ndarray:
        """Per vehicle, the max over its candidate transitions of angle(z) − ``bound``
        (``above``) or ``bound`` − angle(z) (−inf where it has none): the plain
        ``np.where(moving, d − b, −inf).max()`` restricted to the transitions that can
        make it positive."""
        out = np.full(k, -np.inf)
        flat = np.flatnonzero(cand)
        if flat.size:
            d = np.angle(z.reshape(-1)[flat])
            np.maximum.at(out, flat % k, d - bound if above else bound - d)
        return out


def robust_horizontal(
    starts: np.ndarray,
    w_des: np.ndarray,
    lim,
    disc,
    dt: float,
    hold: int = 2,
    kernels: Kernels | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The predicted on-time next velocity w (complex (n,)) nearest ``w_des`` for which the
    reference keeps every transition (each start held 1 … ``hold`` steps) inside the
    speed, acceleration and heading-rate limits; where that set is empty, the plain
    on-time projection. Returns (w', unchanged (n,): w' is w_des, fallback (n,)).

    Each round evaluates only the vehicles still violating a bound: a vehicle whose
    transitions all keep the limits (or that fell back) keeps its bounds, hence its point,
    in every later round, so evaluating it again would give the same result.

    ``kernels``: :func:`gcs.core.kernels.select` (default: by ``GCS_KERNELS`` and the
    fleet's size); with numba the transitions are pre-tested by a compiled scan
    (``kernels.jit.robust_scan``), with the same results."""
    if kernels is None:
        kernels = select(None, w_des.shape[0])
    sv, parts = _start_velocities(starts, kernels.jit)  # (S, n)
    tr = _Transitions(sv, disc.e, lim, dt, hold, kernels.jit, parts)
    return _horizontal(tr, w_des, disc, kernels.jit)


def _horizontal(tr, w_des: np.ndarray, disc, jit):
    """:func:`robust_horizontal` on the transitions ``tr`` of its starts."""
    sv, lim, dt, hold = tr.sv, tr.lim, tr.dt, tr.hold
    vk = sv[0]
    e = disc.e
    speed = np.abs(vk)
    fallback = np.zeros(speed.shape, dtype=bool)
    apply = _rounds_apply(tr, w_des, e, jit)
    if apply and _complex_ops_exact(jit):
        w, on = _rounds_fused(tr, w_des, e, speed, fallback, jit)
    elif apply and _complex_ops_exact(jit, angles=False):
        w, on = _rounds_fused(tr, w_des, e, speed, fallback, jit, numpy_angles=True)
    elif apply:
        rounds = _Rounds(tr, w_des, e, speed, jit)
        bounds, on, scale = rounds.bounds()
        w = rounds.run(bounds, on, fallback, scale)
    else:
        lo, hi = rate_band(speed, lim.v_min, lim.v_max, lim.a_min, lim.a_max, dt)
        a_lo = np.full(speed.shape, lim.omega_min * dt)
        a_hi = np.full(speed.shape, lim.omega_max * dt)
        on = (lo.copy(), hi.copy(), a_lo.copy(), a_hi.copy())
        scale = np.maximum(np.maximum(speed, np.abs(w_des)), 1.0)
        w = _rounds_numpy(tr, w_des, e, (lo, hi, a_lo, a_hi), on, fallback, scale, jit)
    on_lo, on_hi, on_alo, on_ahi = on
    if fallback.any():
        idx = np.flatnonzero(fallback)
        w_on, _ = _point(vk, w_des, on_lo, on_hi, on_alo, on_ahi, e, idx)
        w_bo, ok = _back_off(sv[:, idx], vk[idx], w_on, e[idx], lim, dt, hold, jit)
        w[idx] = w_bo
        fallback[idx] = ~ok
    return w, w == w_des, fallback


def _rounds_numpy(tr, w_des, e, bounds, on, fallback, scale, jit):
    """:func:`_horizontal`'s shrinking rounds as numpy computes them (every backend but
    :class:`_Rounds`'s case): the points w (n,) complex; ``fallback`` (n,) set in place
    where a vehicle's bounds crossed or the rounds did not converge."""
    vk = tr.sv[0]
    lo, hi, a_lo, a_hi = bounds
    on_lo, on_hi, on_alo, on_ahi = on
    w = np.empty(vk.shape, dtype=complex)
    rows = None  # all vehicles in the first round, then those still violating
    for _ in range(ROUNDS):
        w_r, vc = _point(vk, w_des, lo, hi, a_lo, a_hi, e, rows)
        if rows is None:
            w[:] = w_r
        else:
            w[rows] = w_r
        over, under, h_over, h_under = tr.excess(rows, vc)
        bad = (over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)
        if not bad.any():
            break
        # tighten each violated bound to where the on-time point is now, minus the excess
        at = np.flatnonzero(bad)
        sel = at if rows is None else rows[at]
        wb = w_r[at]
        rho = np.abs(wb)
        ang = np.angle(_conj_product(wb, vk[sel], 16 * vk.size))
        if jit is not None:  # the same updates, compiled (jit.tighten)
            jit.tighten(sel, at, over, under, h_over, h_under, rho, ang, scale, lo, hi, a_lo, a_hi)
        else:
            over, under, h_over, h_under = over[at], under[at], h_over[at], h_under[at]
            tiny = 1e-12 * scale[sel]
            hi[sel] = np.where(over > 0, np.minimum(hi[sel], rho - over - tiny), hi[sel])
            lo[sel] = np.where(under > 0, np.maximum(lo[sel], rho + under + tiny), lo[sel])
            a_hi[sel] = np.where(h_over > 0, np.minimum(a_hi[sel], ang - h_over - 1e-13), a_hi[sel])
            a_lo[sel] = np.where(
                h_under > 0, np.maximum(a_lo[sel], ang + h_under + 1e-13), a_lo[sel]
            )
        # an empty robust set: that vehicle falls back to the on-time rectangle
        crossed = (lo > hi) | (a_lo > a_hi)
        if crossed.any():
            fallback |= crossed
            lo = np.where(fallback, on_lo, lo)
            hi = np.where(fallback, on_hi, hi)
            a_lo = np.where(fallback, on_alo, a_lo)
            a_hi = np.where(fallback, on_ahi, a_hi)
        rows = sel[~fallback[sel]]
        if not rows.size:
            break
    else:  # not converged in ROUNDS: those vehicles fall back too
        w_r, vc = _point(vk, w_des, lo, hi, a_lo, a_hi, e, rows)
        w[rows] = w_r
        over, under, h_over, h_under = tr.excess(rows, vc)
        fallback[rows] |= (over > 0) | (under > 0) | (h_over > 0) | (h_under > 0)
    return w


def _rounds_apply(tr, w_des, e, jit) -> bool:
    """Whether :class:`_Rounds` computes the shrinking rounds: with the compiled kernels,
    on arrays of the types it takes, for a fleet small enough that numpy computes every
    element of its products alike whatever the array's size (below :data:`ELIDE_BYTES`,
    as :func:`_point` and :func:`gcs.core.projection._project_angles` assume), with
    limits and Δt that are Python numbers (numpy would compute a float32 limit's products
    in float32)."""
    sv = tr.sv
    return (
        jit is not None
        and 16 * sv.shape[1] < ELIDE_BYTES
        and sv.dtype == np.complex128
        and sv.flags.c_contiguous
        and w_des.dtype == np.complex128
        and w_des.shape == sv.shape[1:]
        and w_des.flags.c_contiguous
        and isinstance(e, np.ndarray)
        and e.dtype == np.float64
        and e.shape == w_des.shape
        and isinstance(tr.dt, int | float)
        and all(isinstance(getattr(tr.lim, k), int | float) for k in _HORIZONTAL_LIMITS)
    )


_HORIZONTAL_LIMITS = ("v_min", "v_max", "a_min", "a_max", "omega_min", "omega_max")


class _Rounds:
    """:func:`_rounds_numpy` with the compiled kernels, the same points bit for bit: each
    round's real arithmetic (the rectangle tests and boundary angles of the on-time points,
    the gathers, the pre-test scan, the worst excesses, the bound updates and the
    fallbacks) in five compiled calls on the round's vehicles, and numpy's complex abs,
    angle, products, exp and cos (whose bits numba does not give) on the few elements that
    need them. What does not change between rounds is computed once for every vehicle:
    |w_des|, arg(w_des·v̄_k), v̂_k, e·v_k, 1 − e and w_des's (1 − e)·v_c (a point inside
    its rectangle is w_des itself). Each element takes the operations it took in
    :func:`_point` and :meth:`_Transitions.excess` (numpy computes an element of these
    products the same in any contiguous array below :data:`ELIDE_BYTES`), so the values
    are theirs; only fewer numpy calls are made (a round on 2–20 vehicles was ~0.15 ms of
    them, docs/benchmarks.md)."""

    def __init__(self, tr, w_des: np.ndarray, e: np.ndarray, speed: np.ndarray, jit) -> None:
        self.tr, self.w_des, self.e, self.speed, self.jit = tr, w_des, e, speed, jit
        vk = self.vk = tr.sv[0]
        n = vk.size
        # what _project_angles computes of w_des for every vehicle, in every round
        self.rho = np.abs(w_des)
        self.delta = np.angle(w_des * vk.conj())
        self.one_e = 1.0 - e
        self.ekv = e * vk
        self.forced_des = self.one_e * ((w_des - self.ekv) / self.one_e)
        self.undef = speed < _EPS
        self._base: np.ndarray | None = None
        self.every = np.arange(n)  # the first round's vehicles
        self.w = np.empty(n, dtype=complex)
        self.forced = np.empty(n, dtype=complex)
        self.bad = np.empty(n, dtype=np.int64)
        self.beta = np.empty(n)
        self.arg = np.empty(n)
        self.r_new = np.empty(n)
        self.base_b = np.empty(n, dtype=complex)
        self.ekv_b = np.empty(n, dtype=complex)
        self.g_b = np.empty(n)
        lim, dt = tr.lim, tr.dt
        heading = tr.pre_hi is not None and tr.pre_lo is not None
        c_hi, s_hi = tr.pre_hi if heading else (1.0, 0.0)
        c_lo, s_lo = tr.pre_lo if heading else (1.0, 0.0)
        v_min, v_max = float(lim.v_min), float(lim.v_max)
        a_lo_dt, a_hi_dt = float(lim.a_min * dt), float(lim.a_max * dt)
        b_hi, b_lo = float(lim.omega_max * dt), float(lim.omega_min * dt)
        self.scan_args = (
            tr.sv, tr._sv_re, tr._sv_im, tr.s0, tr._e_c, tr.hold, v_min, v_max, a_lo_dt,
            a_hi_dt, MIN_SPEED_FOR_HEADING, SPEED_TOL, heading, c_hi, s_hi, c_lo, s_lo,
            b_hi, b_lo, HEADING_TOL,
        )  # fmt: skip
        self.worst_args = (v_min, v_max, a_lo_dt, a_hi_dt, MIN_SPEED_FOR_HEADING, b_hi, b_lo)
        self.ref = 16 * tr.hold * tr.sv.shape[0] * n  # _excess_jit's product size

    def bounds(self):
        """The rounds' starting bounds, the on-time ones and the scale of their margins,
        as :func:`_horizontal`'s numpy computes them (``jit.round_setup``): ((lo, hi,
        a_lo, a_hi), (the same, on time), scale), (n,) each."""
        tr, dt = self.tr, self.tr.dt
        lim = tr.lim
        rows = np.empty((9, self.vk.size))
        self.jit.round_setup(
            self.speed, self.rho, float(lim.v_min), float(lim.v_max), float(lim.a_min * dt),
            float(lim.a_max * dt), float(lim.omega_min * dt), float(lim.omega_max * dt), rows,
        )  # fmt: skip
        return (rows[0], rows[1], rows[2], rows[3]), (rows[4], rows[5], rows[6], rows[7]), rows[8]

    @property
    def base(self) -> np.ndarray:
        """v̂_k (n,) as :func:`gcs.core.projection._outside` computes it (w_des's own
        direction, or +x, where the heading is undefined), on first use."""
        if self._base is None:
            if self.undef.any():
                b = np.where(self.undef, np.where(self.rho > 0, self.w_des, 1.0), self.vk)
                self._base = b / np.abs(b)
            else:
                self._base = self.vk / self.speed
        return self._base

    def evaluate(self, rows: np.ndarray, lo, hi, a_lo, a_hi):
        """One round's points for the vehicles ``rows`` and their worst excesses: (at,
        sel, w_sel, vk_sel, out) of :func:`gcs.core.kernels.jit.round_worst` (no vehicle
        violating: ``at`` empty)."""
        jit, hold = self.jit, self.tr.hold
        nb = jit.round_point(
            rows, self.w_des, self.forced_des, self.rho, self.delta, lo, hi, a_lo, a_hi,
            self.undef, TWO_PI, self.w, self.forced, self.bad, self.beta, self.arg,
        )  # fmt: skip
        if nb:
            cos_arg = np.cos(self.arg[:nb])
            jit.round_radial(
                rows, self.bad, cos_arg, self.rho, lo, hi, self.undef, self.base, self.ekv,
                self.one_e, self.r_new, self.base_b, self.ekv_b, self.g_b,
            )  # fmt: skip
            g = self.g_b[:nb]
            w_b = self.r_new[:nb] * self.base_b[:nb] * np.exp(1j * self.beta[:nb])
            f_b = g * ((w_b - self.ekv_b[:nb]) / g)
        else:
            w_b = f_b = _NO_POINTS
        whole = rows is self.every
        _, r_idx, start, speed, e_p, f_p = jit.round_scan(
            rows, whole, self.bad, w_b, f_b, self.w, self.forced, *self.scan_args
        )
        m = r_idx.size
        if not m:  # no start can break a limit: no vehicle violates (-inf excesses)
            return _NO_ROWS, _NO_ROWS, None, None, None
        # the flagged starts' transitions, as _Transitions._excess_jit evaluates them
        if hold == 1:
            end = np.add(e_p * start, f_p)
            s_end = np.abs(end).reshape(1, m)
            z = _conj_product(end, start, self.ref)
            d = np.arctan2(z.imag, z.real).reshape(1, m)  # np.angle(z)
        else:
            seq = np.empty((hold + 1, m), dtype=complex)
            seq[0] = start
            for j in range(1, hold + 1):
                np.add(e_p * seq[j - 1], f_p, out=seq[j])
            begin, ends = seq[:-1], seq[1:]
            s_end = np.abs(ends)
            d = np.angle(_conj_product(ends, begin, self.ref))
        out = np.empty((4, rows.size))
        got = jit.round_worst(speed, s_end, d, r_idx, rows, self.w, self.vk, *self.worst_args, out)
        return (*got, out)

    def run(self, bounds, on, fallback: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """The rounds: the points w (n,) complex; ``bounds`` (lo, hi, a_lo, a_hi) moved
        and ``fallback`` set in place, as :func:`_rounds_numpy` does."""
        lo, hi, a_lo, a_hi = bounds
        rows = self.every
        n_vk = 16 * self.vk.size
        for r in range(ROUNDS):
            at, sel, w_sel, vk_sel, out = self.evaluate(rows, lo, hi, a_lo, a_hi)
            if not at.size:
                break
            rho = np.abs(w_sel)
            z = _conj_product(w_sel, vk_sel, n_vk)
            ang = np.arctan2(z.imag, z.real)  # np.angle(z)
            rows = self.jit.round_bounds(
                sel, at, out, rho, ang, scale, lo, hi, a_lo, a_hi, *on, fallback, r == 0
            )
            if not rows.size:
                break
        else:  # not converged in ROUNDS: those vehicles fall back too
            at, sel, _, _, _ = self.evaluate(rows, lo, hi, a_lo, a_hi)
            fallback[sel] = True
        return self.w


def _rounds_fused(tr, w_des, e, speed, fallback, jit, numpy_angles: bool = False):
    """:class:`_Rounds` in one compiled call (``jit.rounds_run``, numpy's complex
    arithmetic reproduced: only where :func:`_complex_ops_exact` says it is numpy's to the
    bit): the points w (n,) and the on-time bounds (lo, hi, a_lo, a_hi); ``fallback`` set
    in place. ``numpy_angles``: the same rounds where only numpy's arctan2 is not
    reproduced (AVX-512, ``_complex_ops_exact(jit, angles=False)``): one compiled
    generator (``jit.rounds_steps``) that stops where the rounds need angles (once for
    every vehicle, then twice a round) for numpy to take them, instead of
    :class:`_Rounds`'s five compiled calls and some fifteen numpy calls a round (~40 µs a
    round, 8 rounds after a topology switch; docs/benchmarks.md, session 18)."""
    lim, dt, n = tr.lim, tr.dt, w_des.size
    rows = np.empty((9, n))
    jit.round_setup(
        speed, np.abs(w_des), float(lim.v_min), float(lim.v_max), float(lim.a_min * dt),
        float(lim.a_max * dt), float(lim.omega_min * dt), float(lim.omega_max * dt), rows,
    )  # fmt: skip
    heading = tr.pre_hi is not None and tr.pre_lo is not None
    c_hi, s_hi = tr.pre_hi if heading else (1.0, 0.0)
    c_lo, s_lo = tr.pre_lo if heading else (1.0, 0.0)
    ref = 16 * tr.hold * tr.sv.shape[0] * n  # _excess_jit's product size
    w = np.empty(n, dtype=complex)
    args = (heading, c_hi, s_hi, c_lo, s_lo, _SWAPS and ref >= ELIDE_BYTES)
    with np.errstate(all="ignore"):
        fused = _fused_args(tr, w_des, speed, rows, fallback, w, args)
        if numpy_angles:
            size = max(n, tr.hold * tr.sv.shape[0] * n)
            z, d = np.empty(size, dtype=complex), np.empty(size)
            for count in jit.rounds_steps(*fused, z, d, False):
                part = z[:count]
                np.arctan2(part.imag, part.real, out=d[:count])  # np.angle's bits
        else:
            jit.rounds_run(*fused)
    if np.isnan(w).any():  # a NaN point: which NaN is numpy's to say (the probe's leeway)
        fallback[:] = False
        rounds = _Rounds(tr, w_des, e, speed, jit)
        bounds, on, scale = rounds.bounds()
        return rounds.run(bounds, on, fallback, scale), on
    return w, (rows[4], rows[5], rows[6], rows[7])


def _fused_args(tr, w_des, speed, rows, fallback, w, args) -> tuple:
    """``jit.rounds_run``'s arguments (``args``: the heading pre-test's and the swap)."""
    lim, dt = tr.lim, tr.dt
    heading, c_hi, s_hi, c_lo, s_lo, swaps = args
    return (
        w_des, tr.sv, tr._sv_re, tr._sv_im, tr.s0, tr._e_c, speed, tr.hold, ROUNDS, rows,
        fallback, w, TWO_PI, _EPS, swaps, float(lim.v_min), float(lim.v_max),
        float(lim.a_min * dt), float(lim.a_max * dt), MIN_SPEED_FOR_HEADING, SPEED_TOL,
        heading, c_hi, s_hi, c_lo, s_lo, float(lim.omega_max * dt),
        float(lim.omega_min * dt), HEADING_TOL,
    )  # fmt: skip


_EXACT: dict[tuple[int, bool], bool] = {}


def _complex_ops_exact(jit, angles: bool = True) -> bool:
    """Whether the compiled reproductions of numpy's complex multiply, abs, division by a
    real, exp(1j·x), and of cos and atan2 (``jit.cmul``, ``cabs``, ``cdiv``, ``cexp_i``,
    libm's) give this numpy's bits: a probe, once per process, on random values of every
    magnitude and on signed zeros, subnormals, huge, infinite and NaN parts, in arrays of
    several sizes below the elision threshold (the sizes :func:`_rounds_fused` computes
    on). numpy's SIMD loops differ between CPUs and versions (its multiply fuses one
    product of each part on AVX2, its abs is max·sqrt(1 + r²), not libm's hypot); where
    any bit differs, :class:`_Rounds` keeps them numpy's. ``angles`` False: all but
    atan2 (np.angle), which :func:`_rounds_fused` can leave to numpy."""
    key = (id(jit), angles)
    got = _EXACT.get(key)
    if got is None:
        with np.errstate(all="ignore"):
            got = _EXACT[key] = _probe_complex_ops(jit, angles)
    return got


def _probe_complex_ops(jit, angles: bool = True) -> bool:
    rng = np.random.default_rng(12)
    special = [0.0, -0.0, 1.0, -1.0, 0.5, 3.0, 1e-310, -1e-310, 1e-300, 1e300, -1e300]
    special = np.array([*special, np.inf, -np.inf, np.nan])
    sx, sy = (g.ravel() for g in np.meshgrid(special, special))
    for size in (1, 3, 17, 1000):
        for _ in range(4):
            mag = 10.0 ** rng.uniform(-8, 8, (4, size))
            a = rng.normal(0, 1, size) * mag[0] + 1j * rng.normal(0, 1, size) * mag[1]
            b = rng.normal(0, 1, size) * mag[2] + 1j * rng.normal(0, 1, size) * mag[3]
            c = rng.uniform(-7, 7, size)
            if not _ops_same(jit, a, b, c, angles):
                return False
    for lo in range(0, sx.size, 64):  # every pair of special parts, 64 at a time
        a = sx[lo : lo + 64] + 1j * sy[lo : lo + 64]
        b = a[::-1].copy()
        c = np.resize(special, a.size)
        if not _ops_same(jit, a, b, c, angles):
            return False
    return True


def _ops_same(jit, a: np.ndarray, b: np.ndarray, c: np.ndarray, angles: bool = True) -> bool:
    """The probe's comparison of each reproduction with numpy's, as the rounds call it
    (``angles`` False: but for np.angle)."""
    a, b, c = (np.ascontiguousarray(x) for x in (a, b, c))
    want = (
        a * b,
        a * b.conj(),
        np.abs(a),
        a / np.ascontiguousarray(b.real),
        np.exp(1j * c),
        np.cos(c),
        np.angle(a),
        c * a,
    )
    out = np.empty(a.size, dtype=complex)
    for kind, ref_c in enumerate(want):
        if kind == 6 and not angles:
            continue
        jit.complex_ops(kind, a, b, c, out)
        cplx = ref_c.dtype == complex
        got = out.view(float) if cplx else np.ascontiguousarray(out.real)
        ref = ref_c.view(float) if cplx else ref_c
        # the same bits, or NaN on both sides (which NaN, numpy's SIMD and libm differ:
        # _rounds_fused leaves such results to numpy)
        same = (got.view(np.uint64) == ref.view(np.uint64)) | (np.isnan(got) & np.isnan(ref))
        if not same.all():
            return False
    return True


_EPS = 1e-9
""":func:`gcs.core.projection.project_polar`'s default eps (m/s): below it, no heading."""
_NO_POINTS = np.empty(0, dtype=complex)
_NO_ROWS = np.empty(0, dtype=np.int64)


def _point(vk, w_des, lo, hi, a_lo, a_hi, e, rows):
    """The on-time point w (complex) of the rectangle [lo, hi] × [a_lo, a_hi] nearest
    ``w_des`` and its v_c, for vehicles ``rows`` (None: all)."""
    if rows is not None and 16 * vk.size >= ELIDE_BYTES:
        # a fleet this large: project_polar's products depend on the array's size (see
        # ELIDE_BYTES); compute it for all vehicles, as the plain evaluation did
        w, vc = _point(vk, w_des, lo, hi, a_lo, a_hi, e, None)
        return w[rows], vc[rows]
    if rows is not None:
        vk, w_des, e = vk[rows], w_des[rows], e[rows]
        lo, hi, a_lo, a_hi = lo[rows], hi[rows], a_lo[rows], a_hi[rows]
    w, _ = project_polar(vk, w_des, lo, hi, a_lo, a_hi)
    return w, (w - e * vk) / (1.0 - e)


BACKOFF_ITERATIONS = 30


def _back_off(sv, vk, w_on, e, lim, dt: float, hold: int, jit=None):
    """Where the shrinking rounds failed: the point of the segment from the keep-course
    point w = v_k (v_c = v_k, feasible from every start whose velocity is near v_k) to the
    on-time projection ``w_on`` that is furthest along it and keeps every transition inside
    the limits (bisection). The shrinking moves one bound at a time and can cross two
    bounds (a heading bound from slow late starts, the other from their held steps) where
    a smaller deceleration would satisfy both; the segment finds such a point. Returns
    (w, ok): ok False where even v_c = v_k breaks a limit (w is then ``w_on``); only the
    ok vehicles are bisected (the others' result does not depend on it).

    With numba and ``hold`` 1 (the hold-safe projection's step-by-step part) a compiled
    scan of the first step (``jit.step_scan``, the margins of ``held_scan``) answers every
    point it can for sure, and numpy evaluates the others as without it."""
    tr = _Transitions(sv, e, lim, dt, hold, jit)
    scan = jit is not None and hold == 1
    if scan:
        q = [np.ascontiguousarray(x.T) for x in (tr._sv_re, tr._sv_im, tr.s0)]

    def exact(rows, vc):
        over, under, h_over, h_under = tr.excess(rows, vc)
        return (over <= 0) & (under <= 0) & (h_over <= 0) & (h_under <= 0)

    def feasible(w, rows):
        ee = e if rows is None else e[rows]
        vv = vk if rows is None else vk[rows]
        vc = (w - ee * vv) / (1.0 - ee)
        if not scan:
            return exact(rows, vc)
        cols = np.arange(vc.size) if rows is None else rows
        flags = np.empty(vc.size, dtype=np.uint8)
        jit.step_scan(
            q[0], q[1], q[2], cols, np.ascontiguousarray(vc.real),
            np.ascontiguousarray(vc.imag), np.ascontiguousarray(ee, dtype=float),
            float(lim.v_min), float(lim.v_max), float(lim.a_min), float(lim.a_max),
            float(lim.omega_min), float(lim.omega_max), HELD_TOL, float(dt),
            MIN_SPEED_FOR_HEADING, flags,
        )  # fmt: skip
        good = flags == 0
        und = np.flatnonzero(flags == 2)
        if und.size:
            good[und] = exact(cols[und], vc[und])
        return good

    ok = feasible(vk, None)
    out = w_on.copy()
    rows = np.flatnonzero(ok)
    if not rows.size:
        return out, ok
    v0, d = vk[rows], w_on[rows] - vk[rows]
    lo = np.zeros(rows.shape)
    hi = np.ones(rows.shape)
    for _ in range(BACKOFF_ITERATIONS):
        mid = 0.5 * (lo + hi)
        good = feasible(v0 + mid * d, rows)
        lo = np.where(good, mid, lo)
        hi = np.where(good, hi, mid)
    out[rows] = v0 + lo * d
    return out, ok


def warm_rare_paths(lim, dt: float, hold: int, kernels: Kernels) -> None:
    """Load now (numba's cache) the compiled kernels of the paths a step takes only for
    some vehicles, on one vehicle: the back-off bisection (:func:`_back_off`, reached only
    where the shrinking rounds fail; the process's first one paid ~5.5 ms to load
    ``step_scan``, docs/benchmarks.md), the exact evaluation of the starts the scan
    flags (``excess_max``, for a v_c beyond the speed band; also for some vehicles only,
    as the back-off evaluates them), a shrinking round's update (``tighten``) and a
    whole shrinking round, in one call (:func:`_rounds_fused`) and in :class:`_Rounds`'s
    steps (every one of its kernels): a point beyond the speed band, from starts that do
    not all allow it; and the hold-safe search's kernels (``held_search_pruned``,
    ``held_search_top``), which a warm-up flight reaches only if one of its vehicles turns
    or accelerates hard. The arrays are built as in
    flight, so the kernels take the same signatures (``tests/test_kernel_warmup.py``,
    ``tests/test_rounds_jit.py``). Nothing is kept."""
    if kernels.jit is None:
        return
    v = 0.5 * (float(lim.v_min) + float(lim.v_max))
    sv = np.full((3, 1), complex(v, 0.0))
    e = np.array([0.5])
    _back_off(sv, sv[0].copy(), sv[0].copy(), e, lim, dt, hold, kernels.jit)
    tr = _Transitions(sv, e, lim, dt, hold, kernels.jit)
    far = np.array([complex(2.0 * float(lim.v_max) + 1.0, 0.0)])
    with np.errstate(all="ignore"):  # limits with an infinite band: NaN, flagged too
        tr.excess(None, far)
        # two rows: numpy gathers them into Fortran-ordered parts, as for any subset
        tr.excess(np.zeros(2, dtype=np.int64), np.repeat(far, 2))
        # a shrinking round whose bounds move: starts 10 % slower and faster than v_k
        spread = _Transitions(sv * np.array([[1.0], [0.9], [1.1]]), e, lim, dt, hold, kernels.jit)
        _horizontal(spread, far, _OnlyE(e), kernels.jit)
        # and with numpy's complex arithmetic (a NaN point's rounds, or all of them where
        # the probe found the reproductions not numpy's)
        rounds = _Rounds(spread, far, e, np.abs(spread.sv[0]), kernels.jit)
        bounds, on, scale = rounds.bounds()
        rounds.run(bounds, on, np.zeros(1, dtype=bool), scale)
    # a shrinking round's update, on arrays of the types _horizontal passes (one index,
    # float vectors): a violated speed bound moved
    at = np.zeros(1, dtype=np.int64)
    one = np.ones(1)
    bounds = [np.full(1, v) for _ in range(4)]
    kernels.jit.tighten(at, at, one, -one, -one, -one, one * v, 0.0 * one, one, *bounds)
    # the hold-safe search (robust_horizontal_held), which a step reaches only where a
    # vehicle's step-by-step point is not hold-safe: two vehicles at v commanded beyond
    # their first step's acceleration and heading rate (a step's Δw asks for a v_c some
    # 1/(1 − e) times larger, far past the speed band, so both search), on starts (3, 2, 6)
    # laid out as timing_starts lays them out in flight
    disc = discretise(10.0, 1.0, 1.0, dt, 2)
    starts = np.zeros((3, 2, 6))
    starts[:, :, 3] = v
    a = max(abs(float(lim.a_max)), 1.0) * dt
    w_des = np.array([complex(v + 5.0 * a, 0.0), v * complex(math.cos(1.0), math.sin(1.0))])
    with np.errstate(all="ignore"):
        robust_horizontal_held(starts, w_des, lim, disc, dt, kernels)


class _OnlyE:
    """What :func:`_horizontal` reads of a discretisation: ``e``."""

    def __init__(self, e: np.ndarray) -> None:
        self.e = e


HELD_ROUNDS = 4
HELD_POINTS = 7
""":func:`robust_horizontal_held` searches the segment in HELD_ROUNDS rounds of HELD_POINTS
points each, evaluated in one vectorised call: the segment to 8⁻⁴ = 2.4e-4 of its length
(at most ~1 m/s of Δv a step, so at most ~0.03 m/s² of the command given away) for 4
calls where a bisection needs 12. Each round moves to its highest feasible point
(:func:`_segment_search`; the compiled test evaluates them from the top, so that a round
costs one feasible point's test and those above it, which mostly break at the start tried
first or lie outside the speed band)."""

HELD_GRID = (HELD_POINTS + 1) ** HELD_ROUNDS
"""The search's points are the fractions j / HELD_GRID (j = 1 … HELD_GRID − 1) of the
segment; its result is one of them (or 0, keeping course), the same float whichever way
it is reached (sums of powers of 1/8, exact)."""


def _band_seed(vv: np.ndarray, seg: np.ndarray, ekv: np.ndarray, den: np.ndarray, lim):
    """Where the search's segment leaves the speed band, as a grid index: (m,) float,
    j = ⌊t·HELD_GRID⌋ for the first fraction t at which |v_c| reaches v_max (leaving the
    disc) or v_min (entering the hole at 0) along v_c(t) = v_k + t·seg/(1 − e)
    (``ekv`` = e·v_k, ``den`` = 1 − e), where 0 ≤ j ≤ HELD_GRID − 2; −1 elsewhere (no
    such t below 1, or not finite).

    A guess, not a test: :func:`robust_horizontal_held` takes j only where the exact test
    finds point j feasible and point j + 1 not. After a topology switch ~60 % of the
    searching vehicles run into v_max before any other limit (|v_c| = |v_k + Δw/(1 − e)|,
    ~500 m/s beyond v_k for a step at the acceleration limit with τ_v = 10 s, Δt 0.02 s),
    and between switches most brake into v_min (the held path from v_k runs along v_c's
    line, so its distance from 0 reaches v_min where v_c does): docs/benchmarks.md,
    session 18."""
    with np.errstate(all="ignore"):
        c0 = (vv - ekv) / den  # v_c keeping course
        s = seg / den
        a = s.real * s.real + s.imag * s.imag
        b = c0.real * s.real + c0.imag * s.imag
        r2 = c0.real * c0.real + c0.imag * c0.imag
        # the larger root of |c0 + t·s|² = v_max² (c ≤ 0 inside the band), the smaller
        # of |c0 + t·s|² = v_min² (c > 0, both positive where b < 0), cancellation-free
        c = r2 - float(lim.v_max) ** 2
        root = np.sqrt(b * b - a * c)
        t_max = np.where(b < 0, (root - b) / a, -c / (b + root))
        c = r2 - float(lim.v_min) ** 2
        root = np.sqrt(b * b - a * c)
        t_min = np.where((b < 0) & (root >= 0), c / (root - b), np.inf)  # NaN root: a miss
        j = np.floor(np.minimum(t_max, t_min) * HELD_GRID)
    return np.where((j >= 0) & (j <= HELD_GRID - 2), j, -1.0)


def _band_seed_jit(jit):
    """:func:`_band_seed` compiled (``jit.band_seed``, one pass instead of some 25 numpy
    calls) where the probe finds its complex division numpy's, with arrays of the types
    it takes; else None (numpy's then)."""
    if not _complex_ops_exact(jit, angles=False):
        return None

    def seed(vv, seg, ekv, den, lim):
        arrays = (vv, seg, ekv)
        if not (
            all(a.dtype == np.complex128 for a in arrays)
            and den.dtype == np.float64
            and isinstance(lim.v_max, int | float)
            and isinstance(lim.v_min, int | float)
        ):
            return _band_seed(vv, seg, ekv, den, lim)
        out = np.empty(vv.shape)
        jit.band_seed(
            vv, seg, ekv, den, float(lim.v_max) ** 2, float(lim.v_min) ** 2,
            float(HELD_GRID), out,
        )  # fmt: skip
        return out

    return seed


def _segment_search(
    vv, seg, ekv, den, lim, runs, keep, seed=None
) -> tuple[np.ndarray, np.ndarray, int]:
    """The search of :func:`robust_horizontal_held` along the segments v_k + t·seg, t in
    [0, 1], of the m vehicles that search: (lo (m,), the fraction t found; ok (m,),
    whether that point keeps every limit; how many took the band's seed). Keeping course
    (t = 0) is tested only where nothing further along is found: elsewhere the point found
    keeps every limit whether or not keeping course does.
    ``runs(pts, sub)``: for the fractions ``pts`` (K, k) of the vehicles ``sub`` (k,)
    (indices into m), given highest first, K less the number of each vehicle's points
    before its first that keeps every limit (0 where none does), (k,) int: the rank from
    the bottom of its highest feasible point (the numpy and compiled tests, one answer);
    ``keep(sub)``: whether keeping course keeps every limit, (k,) bool. ``seed``: what
    computes :func:`_band_seed` (None: it; the compiled path passes
    :func:`_band_seed_jit`'s, the same bits).

    First the band's grid point j (:func:`_band_seed`): where point j keeps every limit
    and point j + 1 does not, t = j / HELD_GRID. Then, for the others, HELD_ROUNDS
    rounds of HELD_POINTS points from 0, each moving to its highest feasible point.
    Where a vehicle's feasible points along the grid are the ones up to some J (on every
    tick of the captured benchmark mission: docs/benchmarks.md, session 18), the seed,
    the rounds and the search before session 18 (each round's longest run of feasible
    points from the bottom) all give t = J / HELD_GRID, the same float. Where they are
    not (a feasible point after a gap of infeasible ones), this search may take a point
    further along than that one would: it keeps every limit from every start however
    long it is held (the same exact test), so the result is as safe, only another point
    of the segment. Keeping course last: before session 18 it was tested first for every
    vehicle (0.25 ms of a switch tick at n = 1000), and a vehicle whose keeping course
    broke a limit fell back to its step-by-step point even where a point of the segment
    kept them all; it now takes that point (none did on the captured ticks)."""
    m = len(vv)
    lo = np.zeros(m)
    j = (_band_seed if seed is None else seed)(vv, seg, ekv, den, lim)
    at = np.flatnonzero(j >= 0)
    rest = np.arange(m)
    hits = 0
    if at.size:
        pts = np.stack([j[at] + 1.0, j[at]]) / HELD_GRID  # highest first, as every round's
        hit = runs(pts, at) == 1
        lo[at[hit]] = pts[1, hit]
        rest = np.delete(rest, at[hit])
        hits = int(np.count_nonzero(hit))
    if rest.size:
        lo_r = np.zeros(rest.size)
        width = np.ones(rest.size)
        frac = np.arange(HELD_POINTS, 0, -1)[:, None] / (HELD_POINTS + 1.0)
        for _ in range(HELD_ROUNDS):
            pts = lo_r + frac * width  # (K, k), the highest first
            # the highest feasible point of the round (lo itself where none is)
            lo_r = lo_r + runs(pts, rest) * width / (HELD_POINTS + 1.0)
            width = width / (HELD_POINTS + 1.0)
        lo[rest] = lo_r
    ok = np.ones(m, dtype=bool)
    zero = np.flatnonzero(lo == 0)
    if zero.size:  # nothing further along: keeping course, or the fallback
        ok[zero] = keep(zero)
    return lo, ok, hits


def robust_horizontal_held(
    starts: np.ndarray, w_des: np.ndarray, lim, disc, dt: float, kernels: Kernels | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`robust_horizontal` for references that may be held for any time: the
    first step from every start step by step (``hold`` 1), then, where the reference
    held forever from some start breaks a limit or |v_c| leaves [v_min, v_max]
    (:func:`gcs.core.holdsafe.held_excess`), a point of the segment from the keep-course
    point w = v_k (v_c = v_k) to that w, on a grid of HELD_GRID points, that keeps both
    (:func:`_segment_search`: the last grid point before the segment leaves the speed
    band, where it keeps them and the next does not; else a search of HELD_ROUNDS
    rounds, each moving to its highest point that keeps them). Returns (w', unchanged
    (n,), fallback (n,)): fallback where neither a grid point of the segment nor keeping
    course keeps them (w' is then the step-by-step result).

    Which grid point: the one at which the vehicle's feasible grid points end, where they
    are the ones up to some J (as the search from the bottom before session 18 found;
    every vehicle of 300 ticks of the benchmark mission at n = 1000); where they have
    gaps, another feasible one further along; where keeping course breaks a limit, a
    feasible grid point if there is one (before session 18 such a vehicle fell back).
    Every point returned is tested by the exact test, so it keeps every limit from every
    start however long it is held.

    Cost (issue 12): the held check runs only for candidates whose first step keeps the
    limits, and costs only where bounds cannot rule a start out (:func:`held_breaks`);
    keeping course is evaluated only where the search finds nothing further along. With
    numba the search is compiled per vehicle (:func:`_held_search_jit`,
    :mod:`gcs.core.kernels.held`): each round's points from the highest down to the first
    that is feasible, decided for sure where the kernel can and by numpy where it cannot.
    The results are the plain search's to the bit (``tests/test_hold_safe_equivalence.py``
    keeps it). After a topology switch ~60 % of the searching vehicles take the band's
    point, for one call of two points (docs/benchmarks.md, session 18)."""
    if kernels is None:
        kernels = select(None, w_des.shape[0])
    sv, parts = _start_velocities(starts, kernels.jit)
    vk = sv[0]
    e, tau_v = disc.e, disc.tau_v
    tr = _Transitions(sv, e, lim, dt, 1, kernels.jit, parts)
    w, _, fallback = _horizontal(tr, w_des, disc, kernels.jit)
    w = w.copy()  # it may be w_des itself
    if kernels.jit is not None:
        return _held_search_jit(kernels.jit, tr, sv, w, fallback, w_des, tau_v, lim, dt)

    def feasible(w, idx):
        """(…, m) candidate points w for the vehicles idx (m,): feasible masks."""
        shape = w.shape
        k = int(np.prod(shape[:-1], dtype=int))
        ii = np.tile(idx, k)
        wf = w.reshape(-1)
        vc = (wf - e[ii] * vk[ii]) / (1.0 - e[ii])
        bad = np.zeros(len(ii), dtype=bool)
        for x in tr.excess(ii, vc):
            bad |= x > 0
        # the held check only where the first steps keep every limit
        rest = np.flatnonzero(~bad)
        if rest.size:
            jj = ii[rest]
            bad[rest] = held_breaks(sv[:, jj], vc[rest], tau_v[jj], e[jj], lim, dt, tr.jit)
        return ~bad.reshape(shape)

    good = feasible(w[None], np.arange(len(vk)))[0]
    idx = np.flatnonzero(~good)
    if len(idx):
        vv = vk[idx]
        seg = w[idx] - vv

        def runs(pts, sub):
            g = feasible(vv[sub] + pts * seg[sub], idx[sub])
            return np.where(g.any(axis=0), len(g) - np.argmax(g, axis=0), 0)

        def keep(sub):
            return feasible(vv[sub][None], idx[sub])[0]

        lo, ok, _ = _segment_search(vv, seg, e[idx] * vv, 1.0 - e[idx], lim, runs, keep)
        w[idx] = np.where(ok, vv + lo * seg, w[idx])
        fallback[idx] = ~ok
    fallback[good] = False  # the step-by-step fallback point is then robust after all
    return w, w == w_des, fallback


def _exact_bad(tr, sv, ii, vc, tau_v, e, lim, dt: float) -> np.ndarray:
    """Whether each candidate v_c (k,) of the vehicles ``ii`` breaks a limit in its first
    step from some start (``tr``, hold 1) or held forever (:func:`held_breaks`): the
    numpy evaluation of the plain search."""
    bad = np.zeros(ii.size, dtype=bool)
    for x in tr.excess(ii, vc):
        bad |= x > 0
    rest = np.flatnonzero(~bad)
    if rest.size:
        j = ii[rest]
        bad[rest] = held_breaks(sv[:, j], vc[rest], tau_v[j], e[j], lim, dt)
    return bad


class _HeldSearch:
    """The compiled search (``jit.held_search_pruned``: ``jit.held_search`` with a sure
    group test over each vehicle's starts first) for one fleet: the starts' real and
    imaginary parts and speeds (n, S) (a vehicle's starts side by side), per vehicle the
    start that broke its last candidate and the disc that bounds its starts."""

    def __init__(self, jit, tr, sv, tau_v, lim, dt: float) -> None:
        self.jit, self.tr, self.sv, self.tau_v, self.lim, self.dt = jit, tr, sv, tau_v, lim, dt
        self.e = tr.e
        if tr._sv_t is not None:
            self.q = [*tr._sv_t, np.ascontiguousarray(tr.s0.T)]
        else:
            self.q = [np.ascontiguousarray(x.T) for x in (tr._sv_re, tr._sv_im, tr.s0)]
        self.hint = np.zeros(sv.shape[1], dtype=np.int64)
        # per vehicle the disc bounding its starts, and the search's counts
        # (group-cleared candidates, start tests). The discs of every vehicle at once
        # (jit.group_discs, the same bits; the test of w reaches nearly every vehicle's
        # group test, and the kernel's own, one vehicle at a time on first use, cost
        # ~0.1 ms a tick at n = 1000): the kernel fills a disc only where centre is −1
        self.centre = np.full(sv.shape[1], -1, dtype=np.int64)
        self.rho = np.empty(sv.shape[1])
        re, im = tr._sv_re, tr._sv_im
        if re.dtype == im.dtype == np.float64 and re.flags.c_contiguous and im.flags.c_contiguous:
            jit.group_discs(re, im, self.centre, self.rho)
        self.stats = np.zeros(2, dtype=np.int64)
        self._cols: np.ndarray | None = None  # the vehicles of the last call, and their
        self._per: tuple = ()  # 1 − e, τ_v and e (the search's rounds share them)

    def run(
        self,
        vc: np.ndarray,
        cols: np.ndarray,
        rows: np.ndarray | None = None,
        top: bool = False,
        parts: tuple | None = None,
    ):
        """For candidates v_c (K, m) of the vehicles ``cols`` (m,) (only the ``rows`` of
        them; None: all): how many of each vehicle's points, in order, keep every limit
        (the first step from every start and held forever, |v_c| inside the speed band)
        before the first that does not, (m,) int (K: all of them). ``top``: instead K
        less how many come before the first that keeps every limit (0 where none does;
        ``jit.held_search_top``). The compiled scan decides what it can for sure; numpy
        decides the rest exactly, as the plain search does. ``parts``: v_c's real and
        imaginary parts and band test (K, m), as this computes them, if the caller has
        them (``jit.held_points``)."""
        lim, e = self.lim, self.e
        K, m = vc.shape
        if cols is not self._cols:
            self._cols = cols
            self._per = (
                1.0 - e[cols],
                np.ascontiguousarray(self.tau_v[cols], dtype=float),
                np.ascontiguousarray(e[cols], dtype=float),
            )
        g, tau, e_c = self._per
        if parts is not None:
            re, im, band_bad = parts
        elif vc.dtype == np.complex128 and vc.flags.c_contiguous:  # one compiled pass
            avc = np.abs(vc)
            re, im = np.empty(vc.shape), np.empty(vc.shape)
            band_bad = np.empty(vc.shape, dtype=bool)
            v_min, v_max = float(lim.v_min), float(lim.v_max)
            self.jit.band_split(vc, avc, g, v_min, v_max, re, im, band_bad)
        else:
            avc = np.abs(vc)
            band_bad = (g * (avc - lim.v_max) > 0) | (g * (lim.v_min - avc) > 0)
            re, im = np.ascontiguousarray(vc.real), np.ascontiguousarray(vc.imag)
        begin = np.zeros(m, dtype=np.int64)
        stop = np.full(m, K, dtype=np.int64)
        status = np.zeros(m, dtype=np.uint8)
        rows = np.arange(m) if rows is None else rows
        q_re, q_im, q_abs = self.q
        kernel = self.jit.held_search_top if top else self.jit.held_search_pruned
        while rows.size:
            kernel(
                q_re, q_im, q_abs, cols, re, im, band_bad, tau, e_c, float(lim.v_min),
                float(lim.v_max), float(lim.a_min), float(lim.a_max), float(lim.omega_min),
                float(lim.omega_max), HELD_TOL, float(self.dt), MIN_SPEED_FOR_HEADING, rows,
                begin, self.hint, stop, status, self.centre, self.rho, self.stats,
            )  # fmt: skip
            pend = rows[status[rows] == 2]
            if not pend.size:
                break
            at = stop[pend]
            bad = _exact_bad(
                self.tr, self.sv, cols[pend], vc[at, pend], self.tau_v, e, lim, self.dt
            )
            # the search goes on after it where it is feasible after all (top: where not)
            go = bad if top else ~bad
            rows = pend[go]
            begin[rows] = at[go] + 1
        return K - stop if top else stop


def _held_points_apply(jit, vv, seg, lim) -> bool:
    """Whether ``jit.held_points`` computes the search's candidates: numpy's complex
    products and division reproduced on this machine (the probe), complex128 segments,
    limits that are Python numbers (numpy would compute a float32 limit's band test in
    float32)."""
    return (
        vv.dtype == np.complex128
        and seg.dtype == np.complex128
        and all(isinstance(getattr(lim, k), int | float) for k in ("v_min", "v_max"))
        and _complex_ops_exact(jit, angles=False)
    )


def _held_search_jit(jit, tr, sv, w, fallback, w_des, tau_v, lim, dt: float):
    """:func:`robust_horizontal_held`'s search with the compiled kernels: the same points
    (computed by numpy, as the plain search does), each round's evaluated from the highest
    until the first that is feasible (``jit.held_search_top``: only the highest feasible
    point counts), keeping course only where none is. The results are the plain search's
    to the bit."""
    vk, e = sv[0], tr.e
    hs = _HeldSearch(jit, tr, sv, tau_v, lim, dt)
    every = np.arange(len(vk))
    good = hs.run(((w - e * vk) / (1.0 - e))[None], every) > 0
    idx = np.flatnonzero(~good)
    if len(idx):
        ek, vv = e[idx], vk[idx]
        seg = w[idx] - vv
        ekv, den = ek * vv, 1.0 - ek
        last: list = [None]  # the rounds' vehicles and their arrays, gathered once

        fused = _held_points_apply(jit, vv, seg, lim)

        def runs(pts, sub):
            if last[0] is None or last[0][0] is not sub:
                last[0] = (sub, vv[sub], seg[sub], ekv[sub], den[sub], idx[sub])
            _, v, sg, ev, dn, cols = last[0]
            if fused and pts.dtype == np.float64 and pts.flags.c_contiguous:
                # the candidates and their band test in one compiled pass, the same bits
                vc = np.empty(pts.shape, dtype=complex)
                parts = (np.empty(pts.shape), np.empty(pts.shape), np.empty(pts.shape, bool))
                jit.held_points(
                    pts, v, sg, ev, dn, dn, float(lim.v_min), float(lim.v_max), vc, *parts
                )
                return hs.run(vc, cols, top=True, parts=parts)
            return hs.run(((v + pts * sg) - ev) / dn, cols, top=True)

        def keep(sub):
            v, ev = vv[sub], ek[sub]
            return hs.run(((v - ev * v) / (1.0 - ev))[None], idx[sub]) > 0

        lo, ok, _ = _segment_search(vv, seg, ekv, den, lim, runs, keep, _band_seed_jit(jit))
        w[idx] = np.where(ok, vv + lo * seg, w[idx])
        fallback[idx] = ~ok
    fallback[good] = False  # the step-by-step fallback point is then robust after all
    return w, w == w_des, fallback


def project_robust(
    state: np.ndarray,
    u: np.ndarray,
    prev_refs: np.ndarray | None,
    lim,
    disc,
    tau_z: float,
    tau_zdot: float,
    dt: float,
    slack: int = 1,
    climb_rate: bool = False,
    extra_starts: np.ndarray | None = None,
    kernels: Kernels | None = None,
    hold_safe: bool = False,
    work: dict | None = None,
):
    """Timing-robust minimum adjustment of commands u (n, 3) at states (n, 6).

    ``prev_refs`` are the references in force during the previous steps, (n, 3) or
    (m, n, 3) newest first (None: the vehicle was holding, v_c = v and
    z_c = z + (τ_z/τ_ż) ż). ``disc`` is the model the references are computed for (its
    ``g = τ_v(1 − e)`` is the velocity prediction gain). ``slack``: the setpoint may take
    effect up to that many steps early or late and is then held up to slack + 1 steps
    (1: the cases of the module doc). ``climb_rate``: the vertical reference goes out as a
    climb-rate setpoint, hold-safe for any number of steps; its start may slip by
    ``slack`` steps (:func:`gcs.core.climbrate.robust_climb`). ``extra_starts`` (m, n, 6):
    further states the reference may start from (each then held as the others), e.g.
    where the vehicle is when its uplink lag is not the one the state was predicted with:
    a slip of the setpoint is then also a slip of every setpoint before it, and the
    vehicle is off the predicted path, not on it earlier or later. ``kernels``: see
    :func:`robust_horizontal` (the same results either way). ``hold_safe``: the
    horizontal reference also keeps every limit from every start however long it is
    held, and |v_c| stays inside [v_min, v_max] (:func:`robust_horizontal_held`).
    ``work``: a dict the caller keeps between calls (one per caller; not shared between
    threads) in which the call keeps its largest work array, the starts (overwritten by
    every call, referred to by no result): a fresh 46 x 1000 x 6 array every tick costs
    ~480 page faults, as glibc returns blocks that large to the kernel when they are freed.
    The results do not depend on it.
    Returns (u', changed_xy, changed_z, fallback), (n,) masks.
    """
    r = tau_z / tau_zdot
    n = state.shape[0]
    if kernels is None:
        kernels = select(None, n)
    if prev_refs is None or np.shape(prev_refs)[-2:] != (n, 3):
        prev_refs = np.column_stack([state[:, 3], state[:, 4], state[:, 2] + r * state[:, 5]])
    extra = None
    if extra_starts is not None and len(extra_starts):
        extra = np.asarray(extra_starts, dtype=float)
    buf = None
    if work is not None:  # the caller's work array for the starts, kept between calls
        shape = (1 + 2 * slack + (0 if extra is None else len(extra)), n, 6)
        buf = work.get("starts")
        if buf is None or buf.shape != shape:
            buf = work["starts"] = np.empty(shape)
    starts = timing_starts(state, prev_refs, disc, slack, extra, buf)
    hold = slack + 1
    g = disc.g
    v = state[:, 3] + 1j * state[:, 4]
    w_des = v + g * (u[:, 0] + 1j * u[:, 1])
    if hold_safe:
        w, ok, fb_xy = robust_horizontal_held(starts, w_des, lim, disc, dt, kernels)
    else:
        w, ok, fb_xy = robust_horizontal(starts, w_des, lim, disc, dt, hold, kernels)
    out = np.array(u, dtype=float)
    uc = (w - v) / g
    out[:, 0] = np.where(ok, u[:, 0], uc.real)
    out[:, 1] = np.where(ok, u[:, 1], uc.imag)
    base = state[:, 2] + r * state[:, 5]
    if climb_rate:
        d_des = r * state[:, 5] + tau_z * u[:, 2]
        d, pz, fb_z = robust_climb(state[:, 5], d_des, lim, disc, dt, slack, r, kernels.jit)
        out[:, 2] = np.where(pz, (d - r * state[:, 5]) / tau_z, u[:, 2])
        return out, ~ok, pz, fb_xy | fb_z
    zc, pz, fb_z = robust_vertical(starts, base + tau_z * u[:, 2], lim, disc, dt, hold)
    out[:, 2] = np.where(pz, (zc - base) / tau_z, u[:, 2])
    return out, ~ok, pz, fb_xy | fb_z


__all__ = [
    "project_robust",
    "robust_horizontal",
    "robust_horizontal_held",
    "robust_vertical",
    "timing_starts",
    "warm_rare_paths",
]
