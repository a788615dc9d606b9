"""Uniform-delay stability margin of the linearised formation loop (docs/paper.md S3, S12).

With every delay equal to T (self delays included) and no saturation, each
eigenvalue μ of the coupling matrix (L for the floating channels, L + B for the
pinned ones) gives a characteristic equation

    s² + k3·s + μ (k1 + c·s) e^{−sT} = 0.

At T = 0 every root with μ ≠ 0 is stable for positive gains. Roots cross the
imaginary axis at s = jω where |jω(jω + k3)| = |μ|·|k1 + jcω|, i.e. the positive root of

    ω⁴ + (k3² − |μ|²c²) ω² − |μ|² k1² = 0,

and the smallest T > 0 with e^{−jωT} = −jω(jω + k3) / (μ (k1 + jcω)) is the margin
of that eigenvalue. The loop's margin is the minimum over eigenvalues.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def eigen_margin(mu: complex, k1: float, c: float, k3: float) -> tuple[float, float]:
    """(T, ω): smallest uniform delay T (s) at which eigenvalue μ's loop loses stability,
    and the crossing frequency ω (rad/s). μ = 0 (the floating mode) gives (inf, 0)."""
    m2 = abs(mu) ** 2
    if m2 < 1e-18:
        return math.inf, 0.0
    b = k3 * k3 - m2 * c * c
    w2 = (-b + math.sqrt(b * b + 4.0 * m2 * k1 * k1)) / 2.0
    w = math.sqrt(w2)
    s = 1j * w
    rhs = -s * (s + k3) / (mu * (k1 + c * s))
    # e^{−jωT} = rhs  ⇒  ωT = −arg(rhs) (mod 2π), smallest positive
    phase = (-np.angle(rhs)) % (2.0 * math.pi)
    return float(phase / w), float(w)


def uniform_delay_margin(
    eigenvalues: Iterable[complex], k1: float, c: float, k3: float
) -> tuple[float, complex]:
    """(T_margin, critical μ) over a set of eigenvalues; μ = 0 entries are ignored."""
    best = (math.inf, 0j)
    for mu in eigenvalues:
        t, _ = eigen_margin(complex(mu), k1, c, k3)
        if t < best[0]:
            best = (t, complex(mu))
    return best
