"""Gear backlash in the plant: each motor moves inside its gear's play and drives its arm only when
it rests on a flank.  One source for both paths: these functions run as they are in CPython (the
pure-Python plant) and compiled by numba (the ``fast`` extra), the same operations in the same
order, so both give the same bits (tests/test_backlash.py).  docs/BACKLASH.md states the model.

State (12 floats): x, y, ẋ, ẏ (tool point), δ_1..4 = θ_i − q1_i (each motor's angle θ, at the arm
side, less its arm's angle: where it is in the play, |δ_i| ≤ b_i/2), ω_1..4 = θ̇_i (motor rates).
Contact c_i: +1 or −1 (the motor rests on that flank, δ_i = c_i·b_i/2, rigid with its arm:
ω_i = q̇1_i) or 0 (free in the play).

- Engaged: the rotor is part of its arm (inertia J = rotor inertia × gear² on q1_i, as in the rigid
  model); the drive torque less the motor's friction acts on the arm.  The mesh torque
  λ_i = τ_i − friction(ω_i) − J·q̈1_i is what the flank transmits; it may only push (c_i·λ_i ≥ 0).
- Free: the motor is its own inertia, J·ω̇_i = τ_i − friction(ω_i); its arm gets no torque.
- Separation: c_i·λ_i reaches zero: the drive goes free, no impulse (smooth).
- Contact: |δ_i| reaches b_i/2: an impact.  The generalised velocity (ẋ, ω) jumps by the impulse that
  brings the relative velocity ω_i − q̇1_i to −e times its value before (e: coefficient of
  restitution, 0 = plastic) while every engaged drive stays rigid, in the kinetic-energy metric
  (Mr0 of the arms without rotors, J per motor): energy lost ½·μ·(1 − e²)·v², never made.  An engaged
  drive the impulse would have to pull is released first (a pull worth less than `STICK_SPEED` of
  its motor's velocity is left to the mesh torques: after any switch, an engaged flank that would
  pull, c_i·λ_i < 0, is released).  A rebound slower than `STICK_SPEED` is taken as plastic (no
  Zeno bouncing).

Integration: classical RK4 with the contact mode held.  When a step ends with a switch condition
met (a free motor past a flank, an engaged flank pulling), the step is cut at the switch: the time
is found by the Illinois method on the switching function along the RK4 step from the step's start
(each trial a full RK4 step of that length), the switch is applied there, and the rest of the step
is integrated in the new mode; so RK4 never integrates across a discontinuity.  Drive friction is
the motor's (viscous + tanh-smoothed Coulomb on ω_i, as the rigid model has it on q̇1_i).
"""

from __future__ import annotations

import math
import types
from typing import Any

import numpy as np

from ..config import Friction
from . import plant_kernel

STICK_SPEED = 1e-6  # rad/s: a rebound slower than this is plastic (the contact stays closed)
MAX_EVENTS = 64  # contact switches per RK4 step before the step is refused (status 4)
_ROOT_TIME = 1e-10  # the switch time is located to this fraction of the step
_ROOT_ITERATIONS = 80

# params: [elbow, min_sin_elbow, end_effector_mass, viscous, coulomb, velocity_band, J, restitution]
# then per arm (bx, by, l1, l2, l1², l2², 2·l1, a0, b, c, half play) with a0 the arm's own a (no rotor)
_HEAD = 8
_PER_ARM = 11

# status: 0 ok, 1 out of reach, 2 too close to a singularity, 3 numeric (division by zero), 4 too
# many contact switches in one step


def params(mechanism: Any, friction: Friction, backlash: tuple[float, ...], restitution: float) -> np.ndarray:
    """The constants of a mechanism, its drives' friction and their backlash, packed for the kernel."""
    masses = mechanism.masses
    if mechanism._dyn is None or masses is None:
        raise ValueError("the backlash model needs the mechanism's MassModel")
    j = masses.rotor_inertia_at_arm
    if not j > 0:
        raise ValueError("gear backlash needs a rotor inertia > 0 (the motor moves on its own in the play)")
    head = [
        float(mechanism.geometry.elbow),
        mechanism.min_sin_elbow,
        masses.end_effector_mass,
        friction.viscous,
        friction.coulomb,
        friction.velocity_band,
        j,
        restitution,
    ]
    arms: list[float] = []
    for kin, dyn, play in zip(mechanism._kin, mechanism._dyn, backlash, strict=True):
        _l1, _l2, a, b, c = dyn
        arms += [*kin, a - j, b, c, 0.5 * play]
    return np.array([float(v) for v in head + arms])


def _arms_py(x: float, y: float, vx: float, vy: float, p: Any, arm: Any, mr: Any) -> int:
    """Per arm (rows of `arm`): R1 row (r11, r12), q̇1, and the velocity term of q̈1 = R1·ẍ + that;
    `mr` = (m11, m12, m22, n1, n2) of the arms and the end effector without rotors.  Status."""
    elbow, min_se = p[0], p[1]
    m11, m12, m22, n1, n2 = p[2], 0.0, p[2], 0.0, 0.0
    for i in range(4):
        k = _HEAD + _PER_ARM * i
        bx, by, l1, l2 = p[k], p[k + 1], p[k + 2], p[k + 3]
        l1sq, l2sq, l1x2 = p[k + 4], p[k + 5], p[k + 6]
        a, b, c = p[k + 7], p[k + 8], p[k + 9]
        dx, dy = x - bx, y - by
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        if not r > 0:
            return 1
        ca = (r2 + l1sq - l2sq) / (r * l1x2)
        if not -1.0 < ca < 1.0:
            return 1
        sa = elbow * math.sqrt(1.0 - ca * ca)
        ux, uy = dx / r, dy / r
        c1, s1 = ux * ca - uy * sa, uy * ca + ux * sa
        ex, ey = dx - l1 * c1, dy - l1 * s1
        d = math.sqrt(ex * ex + ey * ey)
        if d == 0.0:
            return 3
        c2, s2 = ex / d, ey / d
        se = s2 * c1 - c2 * s1
        if abs(se) < min_se or se == 0.0:
            return 2
        k1, k2 = l1 * se, l2 * se
        r11, r12 = c2 / k1, s2 / k1
        r21, r22 = -c1 / k2, -s1 / k2
        q1d = r11 * vx + r12 * vy
        q2d = r21 * vx + r22 * vy
        bc = b * (c1 * c2 + s1 * s2)
        bs = b * (s1 * c2 - c1 * s2)
        mr11, mr12 = a * r11 + bc * r21, a * r12 + bc * r22
        mr21, mr22 = bc * r11 + c * r21, bc * r12 + c * r22
        m11 += r11 * mr11 + r21 * mr21
        m12 += r11 * mr12 + r21 * mr22
        m22 += r12 * mr12 + r22 * mr22
        wx = l1 * c1 * q1d * q1d + l2 * c2 * q2d * q2d
        wy = l1 * s1 * q1d * q1d + l2 * s2 * q2d * q2d
        cq1 = r11 * wx + r12 * wy
        cq2 = r21 * wx + r22 * wy
        f1 = a * cq1 + bc * cq2 + bs * q2d * q2d
        f2 = bc * cq1 + c * cq2 - bs * q1d * q1d
        n1 += r11 * f1 + r21 * f2
        n2 += r12 * f1 + r22 * f2
        arm[i, 0], arm[i, 1], arm[i, 2], arm[i, 3] = r11, r12, q1d, cq1
    mr[0], mr[1], mr[2], mr[3], mr[4] = m11, m12, m22, n1, n2
    return 0


def _deriv_py(s: Any, c: Any, tq: Any, p: Any, ds: Any, lam: Any, arm: Any, mr: Any) -> int:
    """ds = d/dt of the state s in contact mode c under motor torques tq (arm side, N·m); lam = the
    mesh torque of each engaged drive (0 for free ones); `arm`, `mr` as `_arms_py` at s.  Status."""
    st = _arms(s[0], s[1], s[2], s[3], p, arm, mr)
    if st:
        return st
    visc, coul, band, j = p[3], p[4], p[5], p[6]
    if band == 0.0:
        return 3
    m11, m12, m22 = mr[0], mr[1], mr[2]
    f1, f2 = -mr[3], -mr[4]
    for i in range(4):
        if c[i] != 0:  # engaged: the rotor turns with the arm, the drive's torque acts on it
            r11, r12, q1d, cq1 = arm[i, 0], arm[i, 1], arm[i, 2], arm[i, 3]
            m11 += j * r11 * r11
            m12 += j * r11 * r12
            m22 += j * r12 * r12
            tau = tq[i] - visc * q1d - coul * math.tanh(q1d / band)
            lam[i] = tau  # the net drive torque for now; less J·q̈1 below
            f1 += r11 * (tau - j * cq1)
            f2 += r12 * (tau - j * cq1)
    det = m11 * m22 - m12 * m12
    if det == 0.0:
        return 3
    ax = (m22 * f1 - m12 * f2) / det
    ay = (m11 * f2 - m12 * f1) / det
    ds[0], ds[1], ds[2], ds[3] = s[2], s[3], ax, ay
    for i in range(4):
        if c[i] != 0:
            qdd = arm[i, 0] * ax + arm[i, 1] * ay + arm[i, 3]
            lam[i] = lam[i] - j * qdd
            ds[4 + i] = 0.0
            ds[8 + i] = qdd
        else:
            w = s[8 + i]
            tau = tq[i] - visc * w - coul * math.tanh(w / band)
            lam[i] = 0.0
            ds[4 + i] = w - arm[i, 2]
            ds[8 + i] = tau / j
    return 0


def _rk4_py(
    s0: Any, k1: Any, c: Any, tq: Any, h: float, p: Any, out: Any, work: Any, arm: Any, mr: Any
) -> int:
    """One RK4 step of length h from s0 (k1 = its derivative) in mode c into out (engaged drives'
    δ and ω set from their contact afterwards by the caller).  `work`: 5 × 12 scratch."""
    tmp, k2, k3, k4, lam = work[0], work[1], work[2], work[3], work[4]
    for n in range(12):
        tmp[n] = s0[n] + 0.5 * h * k1[n]
    st = _deriv(tmp, c, tq, p, k2, lam, arm, mr)
    if st:
        return st
    for n in range(12):
        tmp[n] = s0[n] + 0.5 * h * k2[n]
    st = _deriv(tmp, c, tq, p, k3, lam, arm, mr)
    if st:
        return st
    for n in range(12):
        tmp[n] = s0[n] + h * k3[n]
    st = _deriv(tmp, c, tq, p, k4, lam, arm, mr)
    if st:
        return st
    for n in range(12):
        out[n] = s0[n] + h / 6.0 * (k1[n] + 2.0 * k2[n] + 2.0 * k3[n] + k4[n])
    return 0


def _settle_py(s: Any, c: Any, p: Any, arm: Any) -> None:
    """Engaged drives exactly on their flank and rigid with their arm (`arm` evaluated at s)."""
    for i in range(4):
        if c[i] != 0:
            s[4 + i] = c[i] * p[_HEAD + _PER_ARM * i + 10]
            s[8 + i] = arm[i, 2]


def _switch_py(s: Any, c: Any, lam: Any, p: Any, which: int, side: float) -> float:
    """Switching function of drive `which` at state s (lam: its mesh torques there): > 0 while its
    contact mode holds.  Free: the room left in the play towards flank `side`; engaged: c·λ."""
    if c[which] != 0:
        return c[which] * lam[which]
    return p[_HEAD + _PER_ARM * which + 10] - side * s[4 + which]


def _first_violated_py(s: Any, c: Any, lam: Any, p: Any) -> int:
    """The drive whose contact mode no longer holds at s (most violated), or −1."""
    worst, which = 0.0, -1
    for i in range(4):
        if p[_HEAD + _PER_ARM * i + 10] > 0.0:
            g = _switch(s, c, lam, p, i, 1.0 if s[4 + i] >= 0.0 else -1.0)
            if c[i] != 0:
                g = g * 1e-6  # N·m against rad: only the sign matters, an engaged drive ranks after
            if g < worst:
                worst, which = g, i
    return which


def _impact_py(s: Any, c: Any, p: Any, arm: Any, mr: Any, hit: int, side: float) -> int:
    """Drive `hit` reaches its flank `side` at s: the impact (module docstring) on s's velocities and
    the new contact mode in c.  Returns 1 if it stays engaged (plastic), 0 if it rebounds free."""
    j, e = p[6], p[7]
    m11, m12, m22 = mr[0], mr[1], mr[2]
    det = m11 * m22 - m12 * m12
    i11, i12, i22 = m22 / det, -m12 / det, m11 / det  # Mr0⁻¹
    v_rel = s[8 + hit] - (arm[hit, 0] * s[2] + arm[hit, 1] * s[3])
    if side * v_rel < 0.0:  # reached the flank moving back into the play: no impact
        return 0
    engage = e == 0.0 or e * abs(v_rel) < STICK_SPEED
    target_hit = 0.0 if engage else -e * v_rel
    c[hit] = side  # in the constraint set for the impulse (free again below if it rebounds)
    mat, rhs, sol = np.empty(16), np.empty(4), np.empty(4)
    idx = np.empty(4, dtype=np.int64)
    n = 0
    for _attempt in range(5):
        n = 0
        for i in range(4):
            if c[i] != 0:
                idx[n] = i
                n += 1
        # A M⁻¹ Aᵀ π = target − A·u, rows k: ω_k − R1_k·ẋ (A row: −R1_k on ẋ, 1 on ω_k)
        for a in range(n):
            ia = idx[a]
            ra1, ra2 = arm[ia, 0], arm[ia, 1]
            for b in range(n):
                ib = idx[b]
                rb1, rb2 = arm[ib, 0], arm[ib, 1]
                v = ra1 * (i11 * rb1 + i12 * rb2) + ra2 * (i12 * rb1 + i22 * rb2)
                if a == b:
                    v = v + 1.0 / j
                mat[a * 4 + b] = v
            rel = s[8 + ia] - (ra1 * s[2] + ra2 * s[3])
            rhs[a] = (target_hit if ia == hit else 0.0) - rel
        _solve(mat, rhs, sol, n)
        pulled = -1
        for a in range(n):
            ia = idx[a]
            # π_a acts on motor ia (Δω = π/J); its arm gets −π: a flank can only push (c·(−π) ≥ 0);
            # a pull worth less than STICK_SPEED of motor velocity is left to the mesh torques
            if ia != hit and c[ia] * sol[a] > STICK_SPEED * j:
                pulled = ia
        if pulled < 0:
            break
        c[pulled] = 0  # released by the impact: its motor keeps its velocity
    dvx, dvy = 0.0, 0.0
    for a in range(n):
        ia = idx[a]
        dvx -= arm[ia, 0] * sol[a]
        dvy -= arm[ia, 1] * sol[a]
        s[8 + ia] = s[8 + ia] + sol[a] / j
    s[2] = s[2] + (i11 * dvx + i12 * dvy)
    s[3] = s[3] + (i12 * dvx + i22 * dvy)
    if not engage:
        c[hit] = 0
        return 0
    return 1


def _solve_py(mat: Any, rhs: Any, sol: Any, n: int) -> None:
    """Gaussian elimination of the n × n system mat (row-major, stride 4) · sol = rhs (symmetric
    positive definite: no pivoting).  mat and rhs are overwritten."""
    for k in range(n):
        piv = mat[k * 4 + k]
        for r in range(k + 1, n):
            f = mat[r * 4 + k] / piv
            for q in range(k, n):
                mat[r * 4 + q] = mat[r * 4 + q] - f * mat[k * 4 + q]
            rhs[r] = rhs[r] - f * rhs[k]
    for k in range(n - 1, -1, -1):
        acc = rhs[k]
        for q in range(k + 1, n):
            acc = acc - mat[k * 4 + q] * sol[q]
        sol[k] = acc / mat[k * 4 + k]


def _step_py(
    s: Any, c: Any, tq: Any, h: float, substeps: int, p: Any, flank: Any, changes: Any, tally: Any
) -> int:
    """One control period: `substeps` RK4 steps of length h with contact switches located inside
    them (module docstring).  s, c updated in place; `flank[i]` is drive i's last flank (±1, 0 before
    the first contact), `changes[i]` counts its changes of flank; `tally` adds (impacts,
    separations, energy the impacts dissipated in J).  Status (0 = done)."""
    ds = np.empty(12)
    lam = np.empty(4)
    out = np.empty(12)
    trial = np.empty(12)
    work = np.empty((5, 12))
    arm = np.empty((4, 4))
    mr = np.empty(5)
    st = _deriv(s, c, tq, p, ds, lam, arm, mr)
    if st:
        return st
    for _ in range(substeps):
        left = h
        events = 0
        while True:
            st = _rk4(s, ds, c, tq, left, p, out, work, arm, mr)
            if st:
                return st
            st = _deriv(out, c, tq, p, trial, lam, arm, mr)
            if st:
                return st
            which = _first_violated(out, c, lam, p)
            if which < 0:
                _settle(out, c, p, arm)
                for n in range(12):
                    s[n] = out[n]
                st = _deriv(s, c, tq, p, ds, lam, arm, mr)
                if st:
                    return st
                break
            events += 1
            if events > MAX_EVENTS:
                return 4
            # the earliest switch on [0, left]: Illinois (regula falsi, the kept end's value halved)
            # on the most violated drive's switching function; if another drive's mode has failed by
            # then, its switch came first: search again on [0, that time] for it
            hi = left
            for _candidate in range(5):
                side = 1.0 if out[4 + which] >= 0.0 else -1.0
                ghi = _switch(out, c, lam, p, which, side)
                if c[which] != 0:
                    glo = c[which] * _lam_of(s, ds, c, tq, p, which)
                    at_once = glo <= 0.0
                else:
                    glo = _switch(s, c, lam, p, which, side)
                    st = _arms(s[0], s[1], s[2], s[3], p, arm, mr)
                    if st:
                        return st
                    # on the flank (released there): a switch at once only if it moves out of the play
                    outward = side * (s[8 + which] - (arm[which, 0] * s[2] + arm[which, 1] * s[3]))
                    at_once = glo < 0.0 or (glo == 0.0 and outward > 0.0)
                lo = 0.0
                kept = 0
                for _it in range(_ROOT_ITERATIONS):
                    if hi - lo <= _ROOT_TIME * h or at_once:
                        break
                    tm = (lo * ghi - hi * glo) / (ghi - glo)
                    if not lo < tm < hi:
                        tm = 0.5 * (lo + hi)
                    st = _rk4(s, ds, c, tq, tm, p, trial, work, arm, mr)
                    if st:
                        return st
                    st = _deriv(trial, c, tq, p, out, lam, arm, mr)
                    if st:
                        return st
                    gm = _switch(trial, c, lam, p, which, side)
                    if gm > 0.0:
                        lo, glo = tm, gm
                        if kept == 1:
                            ghi = 0.5 * ghi
                        kept = 1
                    else:
                        hi, ghi = tm, gm
                        if kept == -1:
                            glo = 0.5 * glo
                        kept = -1
                if at_once:
                    hi = 0.0  # the mode fails at once: switch where the step starts
                # the state at the switch; a drive other than `which` failed before it?
                if hi > 0.0:
                    st = _rk4(s, ds, c, tq, hi, p, out, work, arm, mr)
                    if st:
                        return st
                else:
                    for n in range(12):
                        out[n] = s[n]
                st = _deriv(out, c, tq, p, trial, lam, arm, mr)
                if st:
                    return st
                first = which
                for i in range(4):
                    if i != which and p[_HEAD + _PER_ARM * i + 10] > 0.0:
                        gi = _switch(out, c, lam, p, i, 1.0 if out[4 + i] >= 0.0 else -1.0)
                        if gi < 0.0:
                            first = i
                if first == which or hi == 0.0:
                    break
                which = first
            for n in range(12):
                s[n] = out[n]
            st = _arms(s[0], s[1], s[2], s[3], p, arm, mr)
            if st:
                return st
            _settle(s, c, p, arm)
            if c[which] == 0:  # a flank reached
                d = s[4 + which]
                side = 1.0 if d >= 0.0 else -1.0
                s[4 + which] = side * p[_HEAD + _PER_ARM * which + 10]
                if flank[which] != 0 and flank[which] != side:
                    changes[which] += 1
                flank[which] = side
                before = _kinetic(s, p, mr)
                _impact(s, c, p, arm, mr, which, side)
                tally[0] += 1.0
                tally[2] += before - _kinetic(s, p, mr)
                st = _arms(s[0], s[1], s[2], s[3], p, arm, mr)
                if st:
                    return st
                _settle(s, c, p, arm)
            else:  # the flank stopped pushing: free, no impulse
                c[which] = 0
                tally[1] += 1.0
            # an engaged drive whose flank would pull in the new mode is released at once
            for _k in range(4):
                st = _deriv(s, c, tq, p, ds, lam, arm, mr)
                if st:
                    return st
                released = False
                for i in range(4):
                    if c[i] != 0 and p[_HEAD + _PER_ARM * i + 10] > 0.0 and c[i] * lam[i] < 0.0:
                        c[i] = 0
                        released = True
                if not released:
                    break
            left = left - hi
            if left <= 0.0:
                break
    return 0


def _kinetic_py(s: Any, p: Any, mr: Any) -> float:
    """Kinetic energy at s (J): ½ẋᵀMr0ẋ (mr: the arms without rotors at s) + Σ ½J·ω²."""
    vx, vy = s[2], s[3]
    e = 0.5 * (mr[0] * vx * vx + 2.0 * mr[1] * vx * vy + mr[2] * vy * vy)
    for i in range(4):
        e += 0.5 * p[6] * s[8 + i] * s[8 + i]
    return e


def _lam_of_py(s: Any, ds: Any, c: Any, tq: Any, p: Any, which: int) -> float:
    """The mesh torque of engaged drive `which` at s (ds, its derivative, is recomputed)."""
    lam = np.empty(4)
    arm = np.empty((4, 4))
    mr = np.empty(5)
    _deriv(s, c, tq, p, ds, lam, arm, mr)
    return lam[which]


# The Python sources call each other through these names; the compiled copies get their own globals
# in which the names are the compiled functions (`_compile`), so the pure-Python path stays Python.
_arms, _deriv, _rk4, _settle, _switch = _arms_py, _deriv_py, _rk4_py, _settle_py, _switch_py
_first_violated, _impact, _solve, _lam_of = _first_violated_py, _impact_py, _solve_py, _lam_of_py
_kinetic = _kinetic_py
_SOURCES = (
    "_arms",
    "_deriv",
    "_rk4",
    "_settle",
    "_switch",
    "_first_violated",
    "_solve",
    "_impact",
    "_lam_of",
    "_kinetic",
)
_compiled_step: Any = None


def _compile() -> Any:
    """The compiled `_step_py` (numba, cache=True, no fast-math), built on the first call."""
    global _compiled_step
    if _compiled_step is None:
        numba = plant_kernel.numba_module()
        if numba is None:
            raise RuntimeError("numba is not installed")
        jit = numba.njit(cache=True, fastmath=False, error_model="numpy")
        namespace: dict[str, Any] = dict(globals())
        for name in _SOURCES:
            src = globals()[name + "_py"]
            namespace[name] = jit(types.FunctionType(src.__code__, namespace, name + "_py"))
        step = types.FunctionType(_step_py.__code__, namespace, "_step_py")
        _compiled_step = jit(step)
    return _compiled_step


class BacklashKernel:
    """One plant period of the backlash model, compiled when numba is there (`compiled`), else the
    Python source; the same bits either way."""

    def __init__(self, p: np.ndarray, compiled: bool) -> None:
        self.params = p
        self.compiled = compiled
        self._step = _compile() if compiled else _step_py

    def step(
        self,
        s: np.ndarray,
        c: np.ndarray,
        tq: np.ndarray,
        h: float,
        substeps: int,
        flank: np.ndarray,
        changes: np.ndarray,
        tally: np.ndarray,
    ) -> int:
        """One period (`_step_py`): the status, 0 = done."""
        return int(self._step(s, c, tq, h, substeps, self.params, flank, changes, tally))
