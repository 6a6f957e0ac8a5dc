"""The anti-backlash task of a redundant robot (paper ref. [7]): internal torque holds every drive on
one flank of its gear's play, whatever the motion needs.

Four drives for two degrees of freedom leave a two-dimensional null space of R1ᵀ (Z⊥, 4×2): torques
in it move nothing (they only load the closed mechanism), so adding one changes no motion and can
give every drive's torque the sign its side σ_i asks for, |u_i| ≥ preload.  The GPC puts this into
its QP (laws/gpc.py); `Preloaded` adds it to any other law's command (the decentralized and the
centralized PSD): the smallest Z⊥·c with σ_i·(u_i + (Z⊥·c)_i) ≥ preload for every drive.

The sides σ: the sign pattern of the unit null-space vector whose smallest |component| is largest
(ties: more + signs), kept while a null-space vector with that pattern and every σ_i·z_i > 1e-3
exists - so that internal torque alone can hold every drive on its side.  A known side also tells
where each motor sits in its play: half the backlash towards σ_i (the firmware can take that out
of its encoder readings: `redpar_hil.runners.session.home_offsets`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from .laws.base import ControlLaw, LawInput, LawOutput, Reference
from .mechanism import Mechanism

__all__ = ["Preloaded", "choose_sides", "internal_preload", "null_space", "sides_at"]

_TH = np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)
_CIRCLE = np.vstack((np.cos(_TH), np.sin(_TH)))  # unit vectors c: Z⊥·c sweeps the unit null-space circle


def choose_sides(zperp: np.ndarray, previous: tuple[int, ...] | None = None) -> tuple[int, ...]:
    """The anti-backlash sides σ for a null-space basis Z⊥ (4×2), keeping `previous` while it holds
    (module docstring)."""
    c = zperp.astype(float, copy=False) @ _CIRCLE  # 4 × 720 unit null-space vectors
    if previous is not None:
        sig = np.array(previous, dtype=float)[:, None]
        if float((sig * c).min(axis=0).max()) > 1e-3:
            return previous
    margin = np.abs(c).min(axis=0)
    best = float(margin.max())
    candidates = np.flatnonzero(margin >= best - 1e-3)
    signs = np.sign(c[:, candidates])
    pick = int(np.lexsort((-margin[candidates], -signs.sum(axis=0)))[0])
    return tuple(int(v) for v in signs[:, pick])


def internal_preload(
    rows: Sequence[Sequence[float]], sides: Sequence[int], need: Sequence[float]
) -> list[float]:
    """The smallest internal torque Z⊥·c (rows: Z⊥'s 4 rows) with σ_i·(Z⊥·c)_i ≥ need_i for every
    drive: a 2-variable QP, min |c|² s.t. g_iᵀc ≥ need_i, g_i = σ_i·(row i), solved by enumeration:
    its optimum is c = 0 (if feasible) or has one or two active constraints, so it is the shortest
    feasible point among need_i·g_i/|g_i|² and the intersections g_iᵀc = need_i, g_jᵀc = need_j."""
    g = [(sg * r[0], sg * r[1]) for sg, r in zip(sides, rows, strict=True)]
    cands = [(0.0, 0.0)] if max(need) <= 0.0 else []
    cands += [
        (p * gx / (gx * gx + gy * gy), p * gy / (gx * gx + gy * gy))
        for (gx, gy), p in zip(g, need, strict=True)
    ]
    for i in range(4):
        for j in range(i + 1, 4):
            det = g[i][0] * g[j][1] - g[i][1] * g[j][0]
            if abs(det) > 1e-12:
                pi, pj = need[i], need[j]
                if pi == pj:  # (the GPC's uniform preload: its operations, its bits)
                    cands.append((pi * (g[j][1] - g[i][1]) / det, pi * (g[i][0] - g[j][0]) / det))
                else:
                    cands.append(((pi * g[j][1] - pj * g[i][1]) / det, (pj * g[i][0] - pi * g[j][0]) / det))
    tol = [p * (1.0 - 1e-9) if p > 0 else p * (1.0 + 1e-9) for p in need]
    best, best_norm = (0.0, 0.0), math.inf
    for cx, cy in cands:
        nn = cx * cx + cy * cy
        if nn < best_norm and all(gx * cx + gy * cy >= t for (gx, gy), t in zip(g, tol, strict=True)):
            best, best_norm = (cx, cy), nn
    return [r[0] * best[0] + r[1] * best[1] for r in rows]


def null_space(r1: Sequence[Sequence[float]]) -> np.ndarray:
    """Orthonormal basis Z⊥ (4×2) of the null space of R1ᵀ (R1: 4 rows of 2): the internal torques."""
    _, _, vt = np.linalg.svd(np.asarray(r1, dtype=float).T)
    return vt[2:].T


def sides_at(mechanism: Mechanism, x: float, y: float) -> tuple[int, ...]:
    """The sides σ the anti-backlash rule picks at tool point (x, y) of `mechanism`."""
    return choose_sides(null_space(mechanism.r1(mechanism.inverse(x, y))))


class Preloaded:
    """Any control law with an anti-backlash preload added to its command (module docstring): the
    law runs unchanged; its torques get the smallest internal torque (null space of the model's R1ᵀ
    at the measured pose) that puts every drive at least `preload` N·m on its side."""

    def __init__(self, law: ControlLaw, mechanism: Mechanism, preload: float):
        if not preload > 0:
            raise ValueError(f"anti-backlash preload must be > 0 N·m, got {preload!r}")
        self.law = law
        self.mechanism = mechanism
        self.preload = preload
        self.sides: tuple[int, ...] | None = None
        self.last_internal: list[float] = [0.0] * 4

    def __getattr__(self, name: str) -> Any:  # the wrapped law's own attributes (uses_estimate, ...)
        return getattr(self.law, name)

    def reset(self) -> None:
        self.law.reset()
        self.sides = None
        self.last_internal = [0.0] * 4

    def step(self, inp: LawInput, reference: Reference) -> LawOutput:
        out = self.law.step(inp, reference)
        zperp = null_space(self.mechanism.r1(inp.pose))
        self.sides = sides = choose_sides(zperp, self.sides)
        u = out.torque
        need = [self.preload - s * t for s, t in zip(sides, u, strict=True)]
        extra = internal_preload(zperp.tolist(), sides, need)
        self.last_internal = extra
        return replace(out, torque=tuple(t + e for t, e in zip(u, extra, strict=True)))
