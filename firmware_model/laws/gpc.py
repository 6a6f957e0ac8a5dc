"""Generalized Predictive Control of the redundant robot (paper §3.2, eqs. 19-25), with the one-period
command delay of the wire, optional torque limits and anti-backlash preload as a QP.

Model (linearised every period at the state estimate).  The ODE (2), Mr·ẍ + n = R1ᵀ·τ, gives
ẍ = B_c·u + d with B_c = Mr⁻¹R1ᵀ (2×4) and the velocity bias d = −Mr⁻¹n (plus an optional measured
acceleration bias), both held over the horizon.  Zero-order hold at Ts (exact for this double
integrator) gives eq. (19) with X = (x, ẋ):

    X(k+1) = A·X(k) + B·u(k) + e,   A = [[I, Ts·I], [0, I]],   B = [½Ts²·B_c; Ts·B_c],
    e = [½Ts²·d; Ts·d],   x = C·X,  C = [I 0].

Timing (DESIGN.md §4).  At SYNC k the encoders latch x(k); the command u_k computed now acts from
SYNC k+1, while u_{k−1} (sent last period, known) acts during [t_k, t_{k+1}].  So the law first
predicts X(k+1) = A·X̂(k) + B·u_{k−1} + e, then optimises u_k … u_{k+N−1} on the outputs they can
move, x(k+2) … x(k+N+1):  x̂ = G·u + f  (eqs. 20-22 shifted by the delay),

    G[r, l] = C·A^(r−l)·B = (r − l + ½)·Ts²·B_c   for l ≤ r (block lower-triangular Toeplitz),
    f[r]    = x(k+1) + (r+1)·Ts·ẋ(k+1) + ½(r+1)²·Ts²·d,          r, l = 0 … N−1.

Because A is the constant double integrator, every Markov parameter C·A^j·B is a scalar multiple of
B_c:  G = T ⊗ B_c with the constant N×N Toeplitz T[r, l] = (r − l + ½)·Ts².  That is what makes the
law cheap.  With the SVDs T = P·diag(s)·Qᵀ (constant, computed once) and B_c = Y·diag(σ)·Zᵀ (2×4,
closed form from the 2×2 B_c·B_cᵀ each period), the criterion (23)

    J = (x̂ − w)ᵀ(x̂ − w) + λ·uᵀu

separates into 2N scalar problems, and (25) u = (GᵀG + λI)⁻¹Gᵀ(w − f) becomes

    U = Q · [ s_i·σ_j / (s_i²σ_j² + λ) ⊙ Pᵀ(W − F)·Y ] · Zᵀ        (U: N×4, row l = u_{k+l})

- no 4N×4N matrix is formed or factorised; the null-space (internal-torque) part of U is zero, as
the paper notes for λ > 0.  Per period: one N×N by N×2 product and a few N×2 element-wise
operations; only the first row u_k is applied.

Disturbance.  The controller does not know the true geometry, and without a `FrictionModel` not
the drives' friction either; without integral action a constant unmodelled acceleration leaves a
tracking offset of a few Ts²·a.  The optional ``accel_bias`` of :meth:`GPC.step` (the acceleration
bias the estimator learns, ``ToolStateEstimator.accel_bias``) is added to d, which makes the law
offset-free; without friction compensation, on the test circle (r = 20 mm, 0.1 m/s, true plant with
friction) it lowers the RMS error from 9.5 to 2.5 µm (peak 14.7 → 7.3 µm), on the reference path
from 7.8 to 2.3 µm (peak 13.2 → 8.9 µm).  The peaks then sit a few ms after a drive reverses: its
Coulomb friction (±0.3 N·m) flips within about a period, and a bias state has to learn the step.

Friction compensation (``friction=FrictionModel(...)``, the drives' identified friction; the
estimator must be given the same model, see below). The model's input becomes the torque net of the
friction, ẍ = B_c·(u − τ̄_f) + d, with τ̄_f the mean friction over each period. u_k acts during
[t_{k+1}, t_{k+2}]; its τ̄_f is taken along the reference: the previewed positions give the desired
mean tool velocities over that period and the next, (w(k+2) − w(k+1))/Ts and (w(k+3) − w(k+2))/Ts,
R1 at the estimate's pose turns them into joint rates, a linear rate through both gives the rates at
t_{k+1} and t_{k+2}, and `FrictionModel.mean_torque` averages the friction over that ramp. The
penalty is taken on the net torque, J = |x̂ − w|² + λ·Σ|u_l − τ̄_f,l|² (compensating friction is not
"effort" to be traded against tracking, as the preload below), so with the substitution u' = u −
τ̄_f the criterion is (23) in u' and, unconstrained, u_k = u'_k + τ̄_f(k): a feedforward on top of
the unchanged law, one R1 product and four friction means per period. A friction profile along the
horizon would change nothing here (each u'_l absorbs its own τ̄_f,l); τ̄_f(k) is held over the
horizon where the horizon is seen at all - in the constrained modes' bounds, which are on the
command u = u' + τ̄_f. Tried side by side through the full loop: the friction instead as a
disturbance along the horizon in the free response, f − G·vec(τ̄_f) with τ̄_f,l from the previewed
velocities, and the paper's λ·|u|² - which then prices the compensation - tracked the same within
the noise (peak over eight variants of the reference path 2.96 µm on average and 3.23 at worst,
against 2.82 and 3.15) for N×4 friction means and an extra N×N·N×2 product per period. The command
in flight, u_{k−1}, carries last period's feedforward, which the friction during [t_k, t_{k+1}] is
taken to use up: X(k+1) is predicted with u_{k−1} − τ̄_f(k−1). What the estimator must see is the
same split: the torque that acted, less the friction at its own estimated joint rates
(``ToolStateEstimator(friction=...)``). Were it left without the model, its bias would learn the
friction the feedforward already cancels and the law would compensate it twice. The joint-rate
approximation (R1 of the pose at t_k for rates at t_{k+1} … t_{k+2}) misjudges the rate by ~1e-3
rad/s, which matters only where a drive creeps through the Coulomb band (0.04 N·m there, against the
0.6 N·m step uncompensated); exact rates from the inverse kinematics of the previewed points gave no
smaller peak in closed loop (RMS −3 %, with an earlier estimator tuning) for up to three more
inverse kinematics per period. With the slower estimator the model permits
(firmware_model/estimator.py), through the full loop on the reference path (ideal geometry): max 3.0
µm, RMS 1.0 µm, command change per period 0.27 N·m RMS, peak command 2.1 N·m, against 10.4 µm, 2.3
µm, 0.96 N·m and 3.5 N·m without (fixed; float 2.9 vs 9.6 µm). The plant uses the same friction
values: no friction mismatch is simulated (with the plant's friction 30 % off the model, 6.2-7.0 µm;
50 % off, 8.8-10.4 µm, about the uncompensated level).

Constrained mode (paper ref. [7]).  Torque limits |u| ≤ limit on every step of the horizon, and in
anti-backlash mode a one-sided band σ_i·u_i ≥ preload per drive, are box bounds on U.  If the
unconstrained U already satisfies them it is the QP's optimum and is returned as is; otherwise the
QP is solved with DAQP (``firmware_model.qp``).  Its Hessian H = GᵀG + λI = (TᵀT) ⊗ (B_cᵀB_c) + λI
has the known eigen-decomposition (Q ⊗ [Z Z⊥])·diag(s_i²σ̄_j² + λ)·(…)ᵀ, so the factor of H⁻¹ is
handed to the solver and it needs no factorisation; one DAQP workspace is kept, so each QP starts
from the previous period's active set.  σ is the sign pattern of a pure internal-torque vector
(null space of R1ᵀ, the null space of B_c) at the current pose: kept while such a vector still
has all σ_i·z_i > 0, and (re)chosen as the pattern of the unit null-space vector whose smallest
|component| is largest (ties: more + signs), so that internal torque alone can hold every drive
on its side of the backlash whatever the motion needs.  In anti-backlash mode the penalization
is taken relative to that internal torque: J = |x̂ − w|² + λ·Σ|u_l − u_pre|², u_pre = the
smallest Z⊥·c with σ_i·u_pre_i ≥ preload.  G·u_pre = 0, so this changes only what internal torque
costs, not the motion model.  With plain λ|u|² the preload's internal torque (1 N·m on 4 drives over
20 steps: λ·Σ|u|² = 8e-10 m², as much as 6 µm of error on every predicted sample) is traded
against tracking: at 3 N·m preload the
peak error on the test circle grew to 14.3 µm (7.3 µm without preload), with the shifted penalty
it is 7.7 µm; on the reference path 14.9 vs 11.2 µm (8.9 µm without preload).

Precision.  ``precision="float32"`` does the law's own matrix work in IEEE single precision, as an
MCU with a single-precision FPU: the per-period scalar work (B_c, d, the 2×2 eigen-problem, the
prediction of X(k+1)) in ``numpy.float32`` scalars, the N-sized products with float32 arrays summed
over their inner index in sequence (a defined order, not BLAS's: the C firmware's loops give the same
bits; the constant factors are computed in float64 once and stored rounded to float32), the 2×2
eigenvector by square roots alone (no trigonometry, whose last bits differ between libraries).  The
inputs from
the shared mechanism code (Mr, n, R1 in float64) are rounded on entry.  The QP data are formed
in float32, but DAQP's Python binding solves in double (its C code builds in single precision).
The friction feedforward's joint rates and means are float32 too; only the reference's position
differences are taken in double (as the trajectory is stored) and rounded where they meet R1.

Cost (benchmarks/bench_gpc.py, interleaved on the same records): friction compensation adds about
7 µs to `step` in float64 and 13 µs in float32, and 7 / 15 µs to the estimator's update: 13-28 µs
per period, 10-20 % (on a shared machine, whose load scales all of these).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import friction as _friction
from .. import jit
from ..antibacklash import choose_sides, internal_preload
from ..estimator import PRECISIONS, scalar_type
from ..friction import FrictionModel, mean_constants
from ..mechanism import Mechanism
from ..qp import QPResult, QPSolver
from .base import LawInput, LawOutput, Reference

__all__ = ["GPC", "GPCSettings"]


def ordered_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b (2-D) with each sum over the inner index taken in order, k = 0, 1, … (np.add.accumulate
    is a sequential scan; each element-wise operation is exactly rounded): a defined order, where
    BLAS has its own.  The C firmware's loops give the same bits, and so does `ordered_matmul_loops`."""
    return np.add.accumulate(a[:, :, None] * b[None, :, :], axis=1)[:, -1, :]


def ordered_matmul_loops(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`ordered_matmul` as loops - the same products, summed in the same order - which numba compiles
    (jit.py: 13 µs of numpy temporaries at N = 20 become 1 µs)."""
    n, m = a.shape
    p = b.shape[1]
    out = np.empty((n, p), dtype=a.dtype)
    for i in range(n):
        for j in range(p):
            acc = a[i, 0] * b[0, j]
            for k in range(1, m):
                acc = acc + a[i, k] * b[k, j]
            out[i, j] = acc
    return out


def compiled_ordered_matmul() -> Any:
    """`ordered_matmul_loops` compiled (the same bits as `ordered_matmul`), or None without numba."""
    if not jit.available():
        return None
    probes = []
    rng = np.random.default_rng(7)
    for dt in (np.float32, np.float64):
        a, b = rng.standard_normal((5, 3)).astype(dt), rng.standard_normal((3, 4)).astype(dt)
        probes += [(a, b), (a.T.copy().T, b), (b.T, a.T), (a, b.T.copy().T), (a[:, ::2], b[::2])]  # C, F, A
    return jit.compiled_function(ordered_matmul_loops, probes)


_s: Any = float  # friction_feedforward's precision and mean torque (its copies: _FEEDFORWARD)
_mean = _friction.mean_torque


def friction_feedforward(
    jac: tuple[tuple[Any, Any], ...],
    v0x: float,
    v0y: float,
    v1x: float,
    v1y: float,
    constants: tuple[Any, ...],
) -> list[Any]:
    """The mean friction torque per drive over a period whose tool velocity goes linearly from
    (v0x, v0y) to (v1x, v1y) m/s: R1's rows ``jac`` (precision _s) map them to the joint rates."""
    s0x, s0y, s1x, s1y = _s(v0x), _s(v0y), _s(v1x), _s(v1y)
    torques = []
    for i in range(len(jac)):
        ra, rb = jac[i]
        torques.append(_mean(ra * s0x + rb * s0y, ra * s1x + rb * s1y, constants))
    return torques


_FEEDFORWARD = {
    "float64": friction_feedforward,
    "float32": jit.rebound(friction_feedforward, {"_s": np.float32, "_mean": _friction._python_mean32}),
}


@dataclass(frozen=True)
class GPCSettings:
    """The GPC's tuning: horizon N and input penalization λ (N·m⁻² weighting against m² of tracking
    error), plus the optional constraints.  ``torque_limit`` (N·m, arm side) is used when
    ``constrained`` or in anti-backlash mode; ``anti_backlash_preload`` (N·m) > 0 enables the
    one-sided band σ_i·u_i ≥ preload (solved as the QP, with the torque limit)."""

    horizon: int = 20
    penalization: float = 1e-11
    constrained: bool = False
    torque_limit: float = 40.0
    anti_backlash_preload: float | None = None
    precision: str = "float64"

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {self.horizon!r}")
        if not self.penalization > 0:
            raise ValueError(
                f"penalization must be > 0 (λ = 0 leaves the redundancy undetermined), "
                f"got {self.penalization!r}"
            )
        if not self.torque_limit > 0:
            raise ValueError(f"torque_limit must be > 0 N·m, got {self.torque_limit!r}")
        p = self.anti_backlash_preload
        if p is not None and not 0 < p < self.torque_limit:
            raise ValueError(
                f"anti_backlash_preload must be in (0, torque_limit = {self.torque_limit}) N·m, got {p!r}"
            )
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {self.precision!r}"
            )

    @property
    def uses_qp(self) -> bool:
        return self.constrained or self.anti_backlash_preload is not None


class GPC:
    """GPC law (see module docstring).  State between periods: the anti-backlash sign pattern and
    the QP workspace (warm start); everything else is recomputed each period.

    Inspection after each :meth:`step`: ``last_prediction`` (N×2 predicted positions x̂(k+2) …
    x̂(k+N+1) under the optimal inputs), ``last_cost`` (J of eq. 23), ``last_solution`` (N×4, the
    optimal u_k … u_{k+N−1}), ``last_free_response`` (f), ``last_state_next`` (X(k+1)),
    ``last_qp`` (the QP result when one was solved, else None), ``sigma`` (the anti-backlash signs),
    ``last_preload_torque`` (u_pre, anti-backlash mode), ``last_friction_torque`` (the friction
    feedforward τ̄_f(k) in the command, with a `FrictionModel`).  With one, the state between
    periods includes the feedforward in the command in flight."""

    def __init__(
        self,
        mechanism: Mechanism,
        settings: GPCSettings,
        period: float,
        friction: FrictionModel | None = None,
    ):
        if mechanism.masses is None:
            raise ValueError("the GPC's model needs the mechanism's MassModel")
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.mechanism = mechanism
        self.settings = settings
        self.period = period
        self.friction = friction
        self._friction_mean = friction.evaluator(settings.precision) if friction is not None else None
        self._friction_constants = (
            mean_constants(friction, settings.precision) if friction is not None else ()
        )
        self._feedforward = _FEEDFORWARD[settings.precision]
        if settings.precision == "float32" and friction is not None and jit.available():
            self._feedforward = jit.firmware_feedforward(self._feedforward, _friction._python_mean32)
        self._feedforward_compiled = self._feedforward is not _FEEDFORWARD[settings.precision]
        self.horizon = n = settings.horizon
        self._s = scalar_type(settings.precision)
        self._dtype = np.float64 if settings.precision == "float64" else np.float32
        self._f32 = settings.precision == "float32"
        dt = self._dtype
        ts = period
        # constant part: T[r, l] = (r - l + 1/2)·Ts², its SVD, and what the free response needs
        r = np.arange(n)
        t0 = np.where(r[:, None] >= r[None, :], (r[:, None] - r[None, :]) + 0.5, 0.0)
        self.toeplitz = t0 * ts * ts
        p, sv, qt = np.linalg.svd(self.toeplitz)
        steps = (r + 1).astype(float)
        self._free_basis = np.column_stack((steps * ts, 0.5 * steps * steps * ts * ts))  # coeffs of ẋ(k+1), d
        self._pt = p.T.astype(dt)
        self._pt_t = p.astype(dt)
        self._q = qt.T.astype(dt)
        self._q0s_col = (qt.T[0] * sv).astype(dt)[:, None]  # first row of Q (u_k) times s
        self._sv = sv.astype(dt)
        self._sv2 = (sv * sv).astype(dt)
        self._lam = dt(settings.penalization)
        self._toeplitz_t = self.toeplitz.T.astype(dt)
        self._free_basis_dt = self._free_basis.astype(dt)
        self._sv2_col = self._sv2[:, None]
        self._buf = np.empty((n, 4), dtype=dt)
        self._buf[:, 2:] = self._free_basis_dt
        s = self._s
        self._ts, self._half_ts2 = s(ts), s(0.5 * ts * ts)
        self.period_inverse = 1.0 / ts
        self._sqrt = np.sqrt if self._f32 else math.sqrt
        self._ordered_matmul = compiled_ordered_matmul() or ordered_matmul
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the anti-backlash signs, the QP warm start and the inspection fields."""
        self.sigma: tuple[int, ...] | None = None
        self.last_preload_torque: np.ndarray | None = None
        self._bounds_cache: tuple[tuple[int, ...] | None, np.ndarray, np.ndarray] | None = None
        self._qp = QPSolver()
        self.last_qp: QPResult | None = None
        self.last_state_next: tuple[float, float, float, float] | None = None
        self._last: dict[str, Any] | None = None
        zero = self._s(0.0)
        self._ff_prev: tuple[Any, ...] = (zero,) * 4  # friction feedforward inside the command in flight

    # ------------------------------------------------------------------ the model
    def linearize(
        self,
        x_est: tuple[float, float],
        v_est: tuple[float, float],
        accel_bias: tuple[float, float] | None = None,
    ) -> tuple[list[list[Any]], tuple[Any, Any], Any]:
        """(B_c as two rows of 4, d, pose) at the estimate; B_c = Mr⁻¹R1ᵀ, d = −Mr⁻¹n (+ bias)."""
        bc, d, pose, _ = self._linearize(x_est, v_est, accel_bias)
        return bc, d, pose

    def _linearize(
        self,
        x_est: tuple[float, float],
        v_est: tuple[float, float],
        accel_bias: tuple[float, float] | None = None,
    ) -> tuple[list[list[Any]], tuple[Any, Any], Any, list[tuple[Any, Any]]]:
        """`linearize` and R1 (rows (∂q1_i/∂x, ∂q1_i/∂y) in the precision's scalars)."""
        s = self._s
        mech = self.mechanism
        pose, (m11, m12, m22), (n1, n2), r1_rows = mech.model_terms(
            float(x_est[0]), float(x_est[1]), float(v_est[0]), float(v_est[1]), angles=False
        )
        a, b, c = s(m11), s(m12), s(m22)
        det = a * c - b * b
        ia, ib, ic = c / det, -b / det, a / det  # Mr⁻¹ = [[ia, ib], [ib, ic]]
        row0, row1, r1 = [], [], []
        for ra, rb in r1_rows:
            ra, rb = s(ra), s(rb)
            r1.append((ra, rb))
            row0.append(ia * ra + ib * rb)
            row1.append(ib * ra + ic * rb)
        sn1, sn2 = s(n1), s(n2)
        d0, d1 = -(ia * sn1 + ib * sn2), -(ib * sn1 + ic * sn2)
        if accel_bias is not None:
            d0 += s(accel_bias[0])
            d1 += s(accel_bias[1])
        return [row0, row1], (d0, d1), pose, r1

    def discrete_model(
        self,
        x_est: tuple[float, float],
        v_est: tuple[float, float],
        accel_bias: tuple[float, float] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A 4×4, B 4×4, e 4) of eq. (19) at the estimate, X = (x, y, ẋ, ẏ) - for tests and tools."""
        bc, d, _ = self.linearize(x_est, v_est, accel_bias)
        ts = self.period
        bc = np.array(bc, dtype=float)
        d = np.array(d, dtype=float)
        A = np.block([[np.eye(2), ts * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
        B = np.vstack((0.5 * ts * ts * bc, ts * bc))
        e = np.concatenate((0.5 * ts * ts * d, ts * d))
        return A, B, e

    def prediction_matrices(
        self,
        x_est: tuple[float, float],
        v_est: tuple[float, float],
        u_prev: Sequence[float],
        accel_bias: tuple[float, float] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The explicit G (2N×4N) and f (2N) of x̂ = G·u + f, x̂ = (x(k+2), y(k+2), …, y(k+N+1)),
        u = (u_k, …, u_{k+N−1}) stacked drive by drive.  Reference form for tests; `step` never
        builds them."""
        bc, d, _ = self.linearize(x_est, v_est, accel_bias)
        x1, v1 = self._next_state(x_est, v_est, u_prev, bc, d)
        bc = np.array(bc, dtype=float)
        G = np.kron(self.toeplitz, bc)
        F = np.array(x1, float)[None, :] + self._free_basis @ np.array([v1, d], dtype=float)
        return G, F.ravel()

    def _next_state(
        self,
        x_est: Sequence[float],
        v_est: Sequence[float],
        u_prev: Sequence[float],
        bc: list[list[Any]],
        d: tuple[Any, Any],
        friction: Sequence[Any] | None = None,
    ) -> tuple[tuple[Any, Any], tuple[Any, Any]]:
        """X(k+1) = A·X(k) + B·u_{k−1} + e: the period already decided by the command in flight
        (B·(u_{k−1} − friction) when the modelled friction torque during it is given)."""
        s = self._s
        a0, a1 = d
        for j, uj in enumerate(u_prev):
            su = s(uj) if friction is None else s(uj) - friction[j]
            a0 += bc[0][j] * su
            a1 += bc[1][j] * su
        ts, h2 = self._ts, self._half_ts2
        x0, y0, vx, vy = s(x_est[0]), s(x_est[1]), s(v_est[0]), s(v_est[1])
        return (x0 + ts * vx + h2 * a0, y0 + ts * vy + h2 * a1), (vx + ts * a0, vy + ts * a1)

    # ------------------------------------------------------------------ the law
    def step(
        self,
        x_est: tuple[float, float],
        v_est: tuple[float, float],
        u_prev: Sequence[float],
        reference: np.ndarray,
        accel_bias: tuple[float, float] | None = None,
    ) -> list[float]:
        """u_k: the four arm-side torques (N·m) to send now; they act from the next SYNC on.

        ``x_est``, ``v_est``: the tool state estimate at this period's SYNC (m, m/s);
        ``u_prev``: u_{k−1}, the torques sent last period, which act during this period;
        ``reference``: desired positions, shape (N+1, 2) or (N+2, 2), row j = w(k+1+j).  Row 0
        (t_{k+1}) is already decided by u_{k−1} and does not enter the criterion; rows 1 … N are
        w(k+2) … w(k+N+1), the outputs u_k … u_{k+N−1} move; a row N+1 is ignored.  The natural call
        is ``reference = trajectory.preview(k, N + 1)`` (samples k+1 … k+N+1).
        ``accel_bias``: optional estimated acceleration the model misses (m/s², e.g.
        ``ToolStateEstimator.accel_bias``), added to d - offset-free tracking under friction.
        With a `FrictionModel` the result includes the friction feedforward, and ``u_prev`` is
        expected to be the command this law returned last period (quantised), as the cycle passes."""
        n = self.horizon
        ref = np.asarray(reference)
        if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] not in (n + 1, n + 2):
            raise ValueError(
                f"reference must have shape ({n + 1}, 2) or ({n + 2}, 2) - desired positions "
                f"at t_(k+1) … t_(k+N+1) - got {ref.shape}"
            )
        if len(u_prev) != 4:
            raise ValueError(f"u_prev must hold the 4 drive torques, got {len(u_prev)}")
        s = self._s
        dt = self._dtype
        bc, d, _pose, jac = self._linearize(x_est, v_est, accel_bias)
        ff = None
        if self._friction_mean is not None:
            # the model works in torque net of the modelled friction: the command in flight carries
            # last period's feedforward, which the friction during [t_k, t_{k+1}] is taken to eat
            ff = self._friction_feedforward(ref, jac)
            ff_prev, self._ff_prev = self._ff_prev, ff
            x1, v1 = self._next_state(x_est, v_est, u_prev, bc, d, ff_prev)
        else:
            x1, v1 = self._next_state(x_est, v_est, u_prev, bc, d)
        self.last_state_next = (float(x1[0]), float(x1[1]), float(v1[0]), float(v1[1]))

        # B_c = Y·diag(σ)·Zᵀ from the 2×2 B_c·B_cᵀ (closed form, square roots only)
        b0, b1 = bc
        g00 = b0[0] * b0[0] + b0[1] * b0[1] + b0[2] * b0[2] + b0[3] * b0[3]
        g01 = b0[0] * b1[0] + b0[1] * b1[1] + b0[2] * b1[2] + b0[3] * b1[3]
        g11 = b1[0] * b1[0] + b1[1] * b1[1] + b1[2] * b1[2] + b1[3] * b1[3]
        half_sum, half_diff = (g00 + g11) * s(0.5), (g00 - g11) * s(0.5)
        rad = self._sqrt(half_diff * half_diff + g01 * g01)
        sig2 = np.array((half_sum + rad, max(half_sum - rad, s(0.0))), dtype=dt)  # σ1², σ2²
        cs, sn = self._eigenvector(half_diff, g01, rad)  # Y = [[cs, -sn], [sn, cs]]
        yt_bc = (
            [cs * b0[j] + sn * b1[j] for j in range(4)],  # Yᵀ·B_c = diag(σ)·Zᵀ
            [cs * b1[j] - sn * b0[j] for j in range(4)],
        )

        self._last = {
            "x1": x1,
            "v1": v1,
            "d": d,
            "ref": ref,
            "bc": bc,
            "y": (cs, sn),
            "sig2": sig2,
            "yt_bc": yt_bc,
            "U": None,
            "ff": ff,
        }
        if self.settings.uses_qp:
            return self._constrained(bc, sig2, yt_bc, ff)

        # first row only: u_k = Σ_j c_j·(Yᵀ·B_c)_j,  c_j = h_jᵀ·(W − F)·Y_j,  h_j = P·(q0 ⊙ s/(s²σ_j² + λ));
        # W − F = W_rel − F_basis·[ẋ(k+1); d] with W_rel = W − x(k+1) (small float32 cancellation)
        # The two products are sums over their inner index in order (`ordered_matmul`): the arithmetic
        # is defined, and the C firmware does the same loops (no BLAS, whose order and FMA use are its own).
        self.last_qp = None
        buf = self._buf  # [W_rel | F_basis], N×4
        np.subtract(ref[1 : n + 1] if not self._f32 else ref[1 : n + 1].astype(dt), x1, out=buf[:, :2])
        g = self._q0s_col / (self._sv2_col * sig2 + self._lam)  # N×2
        matmul = self._ordered_matmul
        h = matmul(self._pt_t, g)  # P·g, N×2
        hb = matmul(h.T, buf)  # hᵀ·buf, 2×4
        (hw00, hw01, hf00, hf01), (hw10, hw11, hf10, hf11) = hb.tolist()
        vx1, vy1 = v1
        d0, d1 = d
        e00 = s(hw00) - s(hf00) * vx1 - s(hf01) * d0  # (h_0ᵀ(W − F))_x
        e01 = s(hw01) - s(hf00) * vy1 - s(hf01) * d1
        e10 = s(hw10) - s(hf10) * vx1 - s(hf11) * d0
        e11 = s(hw11) - s(hf10) * vy1 - s(hf11) * d1
        c0 = e00 * cs + e01 * sn
        c1 = e11 * cs - e10 * sn
        r0, r1 = yt_bc
        if ff is not None:
            return [float(c0 * r0[j] + c1 * r1[j] + ff[j]) for j in range(4)]
        return [float(c0 * r0[j] + c1 * r1[j]) for j in range(4)]

    def _eigenvector(self, half_diff: Any, g01: Any, rad: Any) -> tuple[Any, Any]:
        """(cos θ, sin θ) of the rotation Y that diagonalises [[g00, g01], [g01, g11]], θ =
        atan2(2·g01, g00 − g11)/2 in (−π/2, π/2], without trigonometry: cos 2θ = half_diff/rad,
        sin 2θ = g01/rad, then the half angle from the larger of cos θ (half_diff ≥ 0) or |sin θ|
        (its sign that of g01), the other by sin 2θ = 2·sin θ·cos θ."""
        s = self._s
        if rad == s(0.0):  # B_c·B_cᵀ a multiple of I: any rotation, θ = 0 as atan2(0, 0)
            return s(1.0), s(0.0)
        half = s(0.5)
        if half_diff >= s(0.0):
            cs = self._sqrt((s(1.0) + half_diff / rad) * half)
            return cs, g01 / rad * half / cs
        sn = self._sqrt((s(1.0) - half_diff / rad) * half)
        if g01 < s(0.0):
            sn = -sn
        return g01 / rad * half / sn, sn

    def _friction_feedforward(self, ref: np.ndarray, jac: list[tuple[Any, Any]]) -> tuple[Any, ...]:
        """Mean friction torque per drive over [t_{k+1}, t_{k+2}] - the period u_k acts in - along the
        reference.  (w(k+2) − w(k+1))/Ts and (w(k+3) − w(k+2))/Ts are the desired mean tool velocities
        over that period and the next, R1 (at the estimate's pose) maps them to joint rates ω_a, ω_b,
        and a linear rate through both gives (3ω_a − ω_b)/2 at t_{k+1} and (ω_a + ω_b)/2 at t_{k+2}:
        the ends of the linear ramp `FrictionModel.mean_torque` averages over."""
        # the tool velocities in double, as the trajectory is stored (float32 mode: each is rounded to
        # single where it meets the single-precision R1)
        (x1, y1), (x2, y2), *rest = ref[:3].tolist()
        inv_ts = self.period_inverse
        vax, vay = (x2 - x1) * inv_ts, (y2 - y1) * inv_ts
        if rest:
            x3, y3 = rest[0]
            vbx, vby = (x3 - x2) * inv_ts, (y3 - y2) * inv_ts
        else:  # N = 1 with N + 1 rows: no second period to see, constant velocity
            vbx, vby = vax, vay
        v0x, v0y = 1.5 * vax - 0.5 * vbx, 1.5 * vay - 0.5 * vby  # at t_{k+1}
        v1x, v1y = 0.5 * (vax + vbx), 0.5 * (vay + vby)  # at t_{k+2}
        torques = self._feedforward(tuple(jac), v0x, v0y, v1x, v1y, self._friction_constants)
        if self._feedforward_compiled:  # numba gives float32 back as Python floats: the same values
            return tuple([np.float32(t) for t in torques])
        return tuple(torques)

    def _error_matrix(self) -> np.ndarray:
        """W − F (N×2) of the last step, formed relative to x(k+1) as in `step`."""
        last = self._last
        dt = self._dtype
        w_rel = np.asarray(last["ref"])[1 : self.horizon + 1].astype(dt) - np.array(last["x1"], dtype=dt)
        return w_rel - self._free_basis_dt @ np.array([last["v1"], last["d"]], dtype=dt)

    def _full_solution(self, e_mat: np.ndarray | None = None) -> np.ndarray:
        """The unconstrained U (N×4) of the last step: Q·[Pᵀ(W − F)·Y ⊙ s/(s²σ²+λ)]·(Yᵀ·B_c);
        ``e_mat`` is W − F when the caller has it already."""
        last = self._last
        dt = self._dtype
        cs, sn = last["y"]
        y_mat = np.array([[cs, -sn], [sn, cs]], dtype=dt)
        if e_mat is None:
            e_mat = self._error_matrix()
        gain = self._sv[:, None] / (self._sv2[:, None] * last["sig2"] + self._lam)
        return self._q @ (((self._pt @ e_mat) @ y_mat) * gain) @ np.array(last["yt_bc"], dtype=dt)

    def _constrained(
        self,
        bc: list[list[Any]],
        sig2: np.ndarray,
        yt_bc: tuple[list[Any], list[Any]],
        ff: tuple[Any, ...] | None = None,
    ) -> list[float]:
        e_mat = self._error_matrix()  # W − F, for the unconstrained optimum and the QP
        U = self._full_solution(e_mat)  # net of the friction feedforward, as the model's inputs
        zperp = self._null_space(bc) if self.settings.anti_backlash_preload is not None else None
        lower, upper = self._bounds(zperp)
        if ff is not None:  # the limits are on the command: net torque + the feedforward (held)
            ff_arr = np.array(ff, dtype=self._dtype)
            lower, upper = lower - ff_arr, upper - ff_arr
        u_pre = None
        if zperp is not None:  # λ prices torque relative to the preload's internal torque
            u_pre = self._preload_torque(zperp)
            U = U + u_pre  # G·u_pre = 0: the same motion, the unconstrained optimum of the shifted J
        tol = 1e-9 * self.settings.torque_limit
        if np.all(lower - tol <= U) and np.all(upper + tol >= U):
            self.last_qp = None  # the unconstrained optimum is feasible, hence the QP's optimum
        else:
            if zperp is None:
                zperp = self._null_space(bc)
            z_range = self._range_basis(sig2, yt_bc)
            U = self._solve_qp(bc, sig2, z_range, zperp, e_mat, lower, upper, u_pre)
        self._last["U"] = U
        if ff is not None:
            return [float(v + f) for v, f in zip(U[0], ff, strict=True)]
        return [float(v) for v in U[0]]

    # ------------------------------------------------------------------ constraints
    def _range_basis(self, sig2: np.ndarray, yt_bc: tuple[list[Any], list[Any]]) -> np.ndarray:
        """Z (4×2), the right singular vectors of B_c: Zᵀ = diag(1/σ)·Yᵀ·B_c."""
        sig = np.sqrt(sig2)
        return (np.array(yt_bc, dtype=self._dtype) / np.where(sig > 0, sig, 1)[:, None]).T

    def _null_space(self, bc: list[list[Any]]) -> np.ndarray:
        """Orthonormal basis Z⊥ (4×2) of the null space of B_c (= that of R1ᵀ: internal torques), in
        closed form: the rows of the Hodge dual of b0∧b1 (b0, b1 the rows of B_c) are orthogonal to
        both rows; the two longest, Gram-Schmidt orthonormalised, span the null space."""
        s = self._s
        a, b = bc
        p01, p02, p03 = a[0] * b[1] - a[1] * b[0], a[0] * b[2] - a[2] * b[0], a[0] * b[3] - a[3] * b[0]
        p12, p13, p23 = a[1] * b[2] - a[2] * b[1], a[1] * b[3] - a[3] * b[1], a[2] * b[3] - a[3] * b[2]
        zero = s(0.0)
        rows = (
            (zero, p23, -p13, p12),
            (-p23, zero, p03, -p02),
            (p13, -p03, zero, p01),
            (-p12, p02, -p01, zero),
        )
        norms = [r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3] for r in rows]
        order = sorted(range(4), key=lambda i: -float(norms[i]))
        inv1 = s(1.0) / self._sqrt(norms[order[0]])
        n1 = [c * inv1 for c in rows[order[0]]]
        best_norm, best = s(-1.0), n1
        for i in order[1:]:  # the longest remainder after removing n1 (the rows have rank 2)
            r = rows[i]
            dot = r[0] * n1[0] + r[1] * n1[1] + r[2] * n1[2] + r[3] * n1[3]
            rem = [r[j] - dot * n1[j] for j in range(4)]
            nn = rem[0] * rem[0] + rem[1] * rem[1] + rem[2] * rem[2] + rem[3] * rem[3]
            if nn > best_norm:
                best_norm, best = nn, rem
        inv2 = s(1.0) / self._sqrt(best_norm)
        return np.array([n1, [c * inv2 for c in best]], dtype=self._dtype).T

    def _preload_torque(self, zperp: np.ndarray) -> np.ndarray:
        """u_pre: the smallest pure internal torque Z⊥·c with σ_i·u_pre_i ≥ preload
        (`antibacklash.internal_preload`)."""
        p = float(self.settings.anti_backlash_preload)
        self.last_preload_torque = np.array(internal_preload(zperp.tolist(), self.sigma, (p, p, p, p)))
        return self.last_preload_torque.astype(self._dtype)

    def _choose_sigma(self, zperp: np.ndarray) -> tuple[int, ...]:
        return choose_sides(zperp, self.sigma)

    def _bounds(self, zperp: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on U (N×4): |u| ≤ limit, and the backlash side σ_i·u_i ≥ preload when enabled."""
        st = self.settings
        if st.anti_backlash_preload is not None and zperp is not None:
            self.sigma = self._choose_sigma(zperp)
        cached = self._bounds_cache
        if cached is not None and cached[0] == self.sigma:
            return cached[1], cached[2]
        lower, upper = np.full(4, -st.torque_limit), np.full(4, st.torque_limit)
        if self.sigma is not None and st.anti_backlash_preload is not None:
            for i, sg in enumerate(self.sigma):
                if sg > 0:
                    lower[i] = st.anti_backlash_preload
                else:
                    upper[i] = -st.anti_backlash_preload
        n = self.horizon
        lower_t, upper_t = np.tile(lower, (n, 1)), np.tile(upper, (n, 1))
        self._bounds_cache = (self.sigma, lower_t, upper_t)
        return lower_t, upper_t

    def _solve_qp(
        self,
        bc: list[list[Any]],
        sig2: np.ndarray,
        z_range: np.ndarray,
        zperp: np.ndarray,
        e_mat: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        u_pre: np.ndarray | None = None,
    ) -> np.ndarray:
        """The box-constrained criterion (23) as a QP, scaled by 1/λ (Hessian eigenvalues ≥ 1);
        ``e_mat`` = W − F."""
        n = self.horizon
        dt = self._dtype
        lam = self._lam
        w_full = np.hstack((z_range, zperp.astype(dt)))  # [Z Z⊥], orthonormal 4×4
        sig2_full = np.concatenate((sig2, np.zeros(2, dtype=dt)))
        root = np.sqrt((self._sv2[:, None] * sig2_full + lam) / lam)  # √eigenvalues of H/λ, [i, j]
        # (H/λ)⁻¹ = L·Lᵀ, L[4l+b, 4i+j] = Q[l, i]·W[b, j] / root[i, j]  (= kron(Q, W)·diag(1/root))
        factor = self._q[:, None, :, None] * (w_full[None, :, None, :] / root[None, None, :, :])
        factor = factor.reshape(4 * n, 4 * n)
        f_lin = (self._toeplitz_t @ e_mat @ np.array(bc, dtype=dt)).ravel() / -lam  # −Gᵀ(w − f)/λ
        if u_pre is not None:
            f_lin = f_lin - np.tile(u_pre, n)
        result = self._qp.solve(
            None,
            f_lin.astype(float, copy=False),
            lower.ravel(),
            upper.ravel(),
            hessian_inverse_factor=factor.astype(float, copy=False),
        )
        self.last_qp = result
        return result.u.reshape(n, 4)

    # ------------------------------------------------------------------ inspection
    @property
    def last_friction_torque(self) -> tuple[float, ...] | None:
        """The friction feedforward added to the last command (N·m per drive), None without a
        `FrictionModel` or before the first step."""
        if self._last is None or self._last["ff"] is None:
            return None
        return tuple(float(v) for v in self._last["ff"])

    @property
    def last_solution(self) -> np.ndarray:
        """Optimal u_k … u_{k+N−1} of the last step (N×4, N·m): the commands, i.e. with friction
        compensation the model's net torques plus the feedforward (held over the horizon)."""
        net = self._net_solution()
        ff = self._last["ff"]
        return net if ff is None else net + np.array(ff, dtype=float)

    def _net_solution(self) -> np.ndarray:
        """The model's inputs u_k … u_{k+N−1} (net of the friction feedforward), N×4."""
        if self._last is None:
            raise RuntimeError("no step yet")
        if self._last["U"] is None:
            self._last["U"] = self._full_solution()
        return np.asarray(self._last["U"], dtype=float)

    @property
    def last_free_response(self) -> np.ndarray:
        """f: predicted x(k+2) … x(k+N+1) with u_k … = 0 (N×2, m)."""
        if self._last is None:
            raise RuntimeError("no step yet")
        x1 = np.array(self._last["x1"], dtype=float)
        return x1[None, :] + self._free_basis @ np.array([self._last["v1"], self._last["d"]], dtype=float)

    @property
    def last_prediction(self) -> np.ndarray:
        """x̂ = G·u + f under the optimal inputs: x(k+2) … x(k+N+1) (N×2, m)."""
        U = self._net_solution()
        bc = np.array(self._last["bc"], dtype=float)
        return self.toeplitz @ U @ bc.T + self.last_free_response

    @property
    def last_cost(self) -> float:
        """The criterion minimised at the applied solution: J of eq. (23), Σ|x̂ − w|² + λ·Σ|u|²
        (anti-backlash mode: λ·Σ|u − u_pre|², see the module docstring)."""
        w = np.asarray(self._last["ref"], dtype=float)[1 : self.horizon + 1]
        err = self.last_prediction - w
        U = self._net_solution()
        if self.settings.anti_backlash_preload is not None and self.last_preload_torque is not None:
            U = U - self.last_preload_torque
        return float(np.sum(err * err) + self.settings.penalization * np.sum(U * U))


class GPCLaw:
    """The GPC behind the common law interface (laws/base.py), with a bumpless start.

    When the cyclic phase begins, the nominal model's estimate of the tool point differs from the
    reference's start by the geometric error (~0.4 mm on the ±0.5 mm robot); handing GPC that step
    at once would saturate the drives in the first periods.  The offset is blended out along the
    horizon's reference over `soft_start_periods` with a smoothstep (acceleration stays continuous)."""

    name = "gpc"
    n_tuning_parameters = 2
    uses_estimate = True  # predicts from the estimated state
    uses_pose_angles = False  # linearises at the estimate, not at the measured pose

    def __init__(self, gpc: GPC, soft_start_periods: int = 50):
        self.gpc = gpc
        self.horizon = gpc.settings.horizon
        self.soft_start_periods = soft_start_periods
        self._offset: tuple[float, float] | None = None

    def reset(self) -> None:
        self.gpc.reset()
        self._offset = None

    def _blend(self, k: int) -> float:
        """Share of the start offset still in the reference at period k (1 → 0)."""
        m = self.soft_start_periods
        if m <= 0 or k >= m:
            return 0.0
        u = k / m
        return 1.0 - u * u * (3.0 - 2.0 * u)

    def step(self, inp: LawInput, reference: Reference) -> LawOutput:
        (xd, yd), _, _ = reference.sample(inp.k)
        w = reference.preview(inp.k, self.horizon + 1)
        x, y, vx, vy = inp.x_est
        if self._offset is None:
            self._offset = (x - xd, y - yd)
        if inp.k < self.soft_start_periods:
            ox, oy = self._offset
            shares = np.array([self._blend(inp.k + 1 + j) for j in range(len(w))])
            w = np.asarray(w) + np.outer(shares, (ox, oy))
        torque = self.gpc.step((x, y), (vx, vy), inp.u_prev, w, inp.accel_bias)
        return LawOutput(torque=tuple(torque), x_des=(xd, yd))
