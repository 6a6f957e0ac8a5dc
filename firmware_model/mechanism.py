"""Kinematics and dynamics of the four-arm planar redundant parallel mechanism (paper Fig. 7, eqs. 1-5).

Arm i turns about its base point B_i. Its driven proximal link (length l1, angle q1_i from +x) carries
the elbow E_i = B_i + l1·u(q1_i); its passive distal link (length l2, absolute angle q2_i) closes on the
tool point P = x:  f_i(s) = B_i + l1·u(q1_i) + l2·u(q2_i) - x = 0,  with u(θ) = (cos θ, sin θ).

Physical coordinates s = (x, y, q1_1..q1_4, q2_1..q2_4) (10), constraints f = 0 (8), so the tool
point x (2) is the independent coordinate.  The same code serves the controller (nominal geometry)
and the plant (true geometry): it is written once, here, on the firmware side (DESIGN.md §5).  Its
transcendental functions (sin, cos, atan2, acos) are a parameter: the C library's for the plant,
the firmware's own for the controller (elementary.py), which the C firmware computes bit for bit
alike; the rest is +, −, ×, ÷ and √, exactly rounded everywhere.

The per-cycle paths (`inverse`, `r1`, `forward`, `reduced_dynamics`) use plain Python floats: on
arrays of 2-10 elements numpy costs 5-30x more per operation.  The numpy matrix forms (`mass_matrix`,
`constraint_jacobian`, `null_space_basis`, `accel_dae`) are the reference the tests hold them to.
`dynamics_terms` is the plant's fused form of `inverse` + `reduced_dynamics` + `r1` (no Pose, no
angles; the same rotation as `inverse`, the same operations): the integrator evaluates it four times
per control period.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from . import jit
from .elementary import LIBM, ElementaryFunctions

N_ARMS = 4


class WorkspaceError(ValueError):
    """A tool point the mechanism cannot reach, or reaches only close to a singularity.

    The values behind the message are kept (the C firmware reports them, the message is made here):
    ``kind`` "reach" (``value`` = the distance to the arm's base, ``limits`` = (l1, l2)) or
    "singular" (``value`` = sin(q2 - q1), ``limits`` = (min_sin_elbow,)), ``arm`` 0-based."""

    def __init__(self, kind: str, x: float, y: float, arm: int, value: float, limits: tuple[float, ...]):
        self.kind, self.x, self.y, self.arm, self.value, self.limits = kind, x, y, arm, value, limits
        if kind == "reach":
            l1, l2 = limits
            text = (
                f"tool point ({x:.6f}, {y:.6f}) m is out of reach of arm {arm + 1}: distance "
                f"{value:.6f} m to its base, reachable range ({abs(l1 - l2):.6f}, {l1 + l2:.6f}) m"
            )
        else:
            text = (
                f"tool point ({x:.6f}, {y:.6f}) m is too close to a singularity of arm {arm + 1}: "
                f"|sin(q2-q1)| = {abs(value):.3f}, the margin requires >= {limits[0]:.3f}"
            )
        super().__init__(text)


@dataclass(frozen=True)
class Geometry:
    """Where the arms stand and how long their links are (m).  One entry per arm."""

    base_points: tuple[tuple[float, float], ...]
    proximal_lengths: tuple[float, ...]
    distal_lengths: tuple[float, ...]
    elbow: int = 1  # +1: q1 = direction(B->P) + elbow angle, the branch of DESIGN.md §2

    def __post_init__(self) -> None:
        if not (len(self.base_points) == len(self.proximal_lengths) == len(self.distal_lengths) == N_ARMS):
            raise ValueError(f"geometry needs exactly {N_ARMS} arms")
        if self.elbow not in (1, -1):
            raise ValueError(f"elbow must be +1 or -1, got {self.elbow}")
        for i, (l1, l2) in enumerate(zip(self.proximal_lengths, self.distal_lengths, strict=True)):
            if not (l1 > 0 and l2 > 0):
                raise ValueError(f"arm {i + 1}: link lengths must be positive, got l1={l1}, l2={l2}")


def geometry_vector(geometry: Geometry) -> np.ndarray:
    """The 16 geometric parameters as one vector (m): B_1x, B_1y, ..., B_4y, l1_1..4, l2_1..4."""
    return np.array(
        [*(v for b in geometry.base_points for v in b), *geometry.proximal_lengths, *geometry.distal_lengths]
    )


def geometry_from_vector(p: np.ndarray | list[float], elbow: int = 1) -> Geometry:
    """The inverse of `geometry_vector`."""
    v = [float(a) for a in p]
    n = N_ARMS
    base = tuple((v[2 * i], v[2 * i + 1]) for i in range(n))
    return Geometry(base, tuple(v[2 * n : 3 * n]), tuple(v[3 * n : 4 * n]), elbow)


GEOMETRY_PARAMETERS = (
    *(f"B{i + 1}{c}" for i in range(N_ARMS) for c in "xy"),
    *(f"l1_{i + 1}" for i in range(N_ARMS)),
    *(f"l2_{i + 1}" for i in range(N_ARMS)),
)
"""Names of the entries of `geometry_vector`."""


@dataclass(frozen=True)
class MassModel:
    """Mass properties at the arm side (kg, m, kg·m²).  Inertias are about each link's centre of mass."""

    proximal_mass: float
    proximal_com: float
    proximal_inertia: float
    distal_mass: float
    distal_com: float
    distal_inertia: float
    end_effector_mass: float
    rotor_inertia_at_arm: float  # rotor inertia × gear ratio²

    def arm_coefficients(self, l1: float) -> tuple[float, float, float]:
        """(a, b, c) of one arm's 2×2 mass matrix [[a, b·cos(q1-q2)], [b·cos(q1-q2), c]]."""
        a = (
            self.proximal_mass * self.proximal_com**2
            + self.proximal_inertia
            + self.rotor_inertia_at_arm
            + self.distal_mass * l1**2
        )
        b = self.distal_mass * l1 * self.distal_com
        c = self.distal_mass * self.distal_com**2 + self.distal_inertia
        return a, b, c


class Pose(NamedTuple):
    """The configuration belonging to one tool point: drive angles q1, passive angles q2, and the
    sines/cosines the Jacobians reuse.  `sin_elbow[i]` = sin(q2_i - q1_i) (0 at an arm singularity)."""

    x: float
    y: float
    q1: tuple[float, ...]
    q2: tuple[float, ...]
    c1: tuple[float, ...]
    s1: tuple[float, ...]
    c2: tuple[float, ...]
    s2: tuple[float, ...]
    sin_elbow: tuple[float, ...]


@dataclass(frozen=True)
class ForwardResult:
    """Tool point from the four drive angles by least squares; `residual[i]` (m) is how far arm i's
    distal link misses the solution - zero for a consistent geometry, the inaccuracy otherwise."""

    x: float
    y: float
    residual: tuple[float, ...]
    iterations: int

    @property
    def residual_norm(self) -> float:
        acc = 0.0  # summed in order (sum() of floats is compensated from Python 3.12 on; the C is not)
        for r in self.residual:
            acc += r * r
        return math.sqrt(acc)


class Mechanism:
    """Kinematics and dynamics of one geometry (nominal for the controller, true for the plant)."""

    def __init__(
        self,
        geometry: Geometry,
        masses: MassModel | None = None,
        min_sin_elbow: float = 0.2,
        functions: ElementaryFunctions = LIBM,
    ):
        self.geometry = geometry
        self.masses = masses
        self.min_sin_elbow = min_sin_elbow
        # the transcendental functions: the C library's (the plant), or the firmware's own, which the
        # C firmware computes bit for bit alike (the controller: elementary.FIRMWARE)
        self.functions = functions
        self._arms = tuple(
            (b[0], b[1], l1, l2)
            for b, l1, l2 in zip(
                geometry.base_points, geometry.proximal_lengths, geometry.distal_lengths, strict=True
            )
        )
        self._coef = (
            tuple(masses.arm_coefficients(l1) for l1 in geometry.proximal_lengths) if masses else None
        )
        self._model_key: tuple[float | bool, ...] | None = None  # model_terms' memo
        self._model_terms: Any = None
        # per-arm constants of the hot paths: (bx, by, l1, l2, l1², l2², 2·l1) and (l1, l2, a, b, c)
        self._kin = tuple((bx, by, l1, l2, l1 * l1, l2 * l2, 2.0 * l1) for bx, by, l1, l2 in self._arms)
        self._inverse_arms, self._forward_arms, self._forward_python, self._reduced_terms = _kernels(
            functions
        )
        self._dyn = (
            tuple((l1, l2, *abc) for (_bx, _by, l1, l2), abc in zip(self._arms, self._coef, strict=True))
            if self._coef
            else None
        )

    # ------------------------------------------------------------------ kinematics
    def inverse(self, x: float, y: float, angles: bool = True, passive: bool = True) -> Pose:
        """Drive and passive angles for tool point (x, y) on the configured elbow branch.

        The sines and cosines come by rotation, with square roots only (as in `dynamics_terms`, the
        same operations): u(q1) is the unit vector B→P turned by the elbow angle (its cosine from the
        law of cosines), u(q2) = (P − E)/|P − E|.  The angles themselves (q1 = atan2(B→P) ± the elbow
        angle, q2 = atan2(P − E)) take the mechanism's `functions`; ``angles=False`` leaves them out
        (empty) for a caller that needs only the Jacobians, ``passive=False`` leaves out q2 alone
        (for a caller that needs the drive angles: the firmware's own atan2 costs time).
        Raises WorkspaceError naming the point, the arm and the margin if an arm cannot reach it or
        would be closer to its stretched/folded singularity than `min_sin_elbow`."""
        status, i, value, q1s, q2s, c1s, s1s, c2s, s2s, ses = self._inverse_arms(
            x, y, self._kin, self.geometry.elbow, self.min_sin_elbow, angles, passive
        )
        if status == _REACH:
            raise _out_of_reach(x, y, i, value, self._kin[i][2], self._kin[i][3])
        if status == _SINGULAR:
            raise _too_singular(x, y, i, value, self.min_sin_elbow)
        return Pose(x, y, tuple(q1s), tuple(q2s), tuple(c1s), tuple(s1s), tuple(c2s), tuple(s2s), tuple(ses))

    def r1(self, pose: Pose) -> tuple[tuple[float, float], ...]:
        """R1 = ∂q1/∂x (4×2, rad/m), eqs. (4)-(5): row i = u(q2_i) / (l1·sin(q2_i - q1_i))."""
        return tuple(
            (c2 / (arm[2] * se), s2 / (arm[2] * se))
            for arm, c2, s2, se in zip(self._arms, pose.c2, pose.s2, pose.sin_elbow, strict=True)
        )

    def r2(self, pose: Pose) -> tuple[tuple[float, float], ...]:
        """R2 = ∂q2/∂x (4×2, rad/m): row i = -u(q1_i) / (l2·sin(q2_i - q1_i))."""
        return tuple(
            (-pose.c1[i] / (arm[3] * pose.sin_elbow[i]), -pose.s1[i] / (arm[3] * pose.sin_elbow[i]))
            for i, arm in enumerate(self._arms)
        )

    def conditioning(self, pose: Pose) -> float:
        """Smallest |sin(q2_i - q1_i)| over the arms: 1 for a right-angled elbow, 0 at a singularity."""
        return min(abs(s) for s in pose.sin_elbow)

    def check_workspace(self, x: float, y: float) -> float:
        """Raise WorkspaceError unless (x, y) is reachable with margin; return the conditioning."""
        return self.conditioning(self.inverse(x, y))

    def forward(
        self,
        q1: tuple[float, ...] | list[float],
        guess: tuple[float, float] = (0.0, 0.0),
        tol: float = 1e-13,
        max_iter: int = 30,
    ) -> ForwardResult:
        """Tool point from the four drive angles: Gauss–Newton least squares over the redundant arms.

        Each drive angle puts its elbow E_i; the tool point should lie at distance l2 from every
        elbow.  Minimises Σ(|x - E_i| - l2_i)², started from `guess` (the last estimate in a loop)."""
        x, y, res, it = self._forward_arms(tuple(q1), guess[0], guess[1], self._arms, tol, max_iter)
        if not (math.isfinite(x) and math.isfinite(y)) and self._forward_arms is not self._forward_python:
            # a division by zero: numba's float result, where Python raises - as Python does
            x, y, res, it = self._forward_python(tuple(q1), guess[0], guess[1], self._arms, tol, max_iter)
        return ForwardResult(x, y, tuple(res), it)

    def closure_jacobians(
        self, q1: tuple[float, ...] | list[float], x: float, y: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of `forward`'s arm residuals r_i = |P - E_i| - l2_i at tool point P = (x, y):
        (∂r/∂P, 4×2; ∂r/∂geometry, 4×16) with the geometry ordered as `geometry_vector`
        (B_1x, B_1y, ..., B_4y, l1_1..l1_4, l2_1..l2_4).  Kinematic calibration identifies the
        geometry from these loop-closure residuals; the drive angles q1 are held fixed."""
        jp = np.zeros((N_ARMS, 2))
        jg = np.zeros((N_ARMS, 4 * N_ARMS))
        for i, ((bx, by, l1, _l2), q) in enumerate(zip(self._arms, q1, strict=True)):
            c, s = math.cos(q), math.sin(q)
            dx, dy = x - (bx + l1 * c), y - (by + l1 * s)
            d = math.hypot(dx, dy)
            ux, uy = dx / d, dy / d
            jp[i] = (ux, uy)
            jg[i, 2 * i : 2 * i + 2] = (-ux, -uy)  # moving B_i moves E_i
            jg[i, 2 * N_ARMS + i] = -(ux * c + uy * s)  # a longer l1 moves E_i along u(q1)
            jg[i, 3 * N_ARMS + i] = -1.0
        return jp, jg

    # ------------------------------------------------------------------ dynamics (per-cycle forms)
    def joint_rates(self, pose: Pose, vx: float, vy: float) -> tuple[list[float], list[float]]:
        """(q1', q2') from the tool velocity: ṡ = R·ẋ (eq. 3)."""
        q1d, q2d = [], []
        for i, (_bx, _by, l1, l2) in enumerate(self._arms):
            se = pose.sin_elbow[i]
            q1d.append((pose.c2[i] * vx + pose.s2[i] * vy) / (l1 * se))
            q2d.append(-(pose.c1[i] * vx + pose.s1[i] * vy) / (l2 * se))
        return q1d, q2d

    def reduced_dynamics(
        self, pose: Pose, vx: float, vy: float
    ) -> tuple[tuple[float, float, float], tuple[float, float], list[float]]:
        """ODE (2) in x:  Mr·ẍ + n = R1ᵀ·τ,  with Mr = RᵀMR, n = RᵀMṘẋ + Rᵀh (velocity terms).

        Returns (Mr as (m11, m12, m22), n as (n1, n2), q1') - friction is the caller's (drive side)."""
        m11, m12, m22, n1, n2, _r1x, _r1y, q1d = self._pose_terms(pose, vx, vy)
        return (m11, m12, m22), (n1, n2), q1d

    def _pose_terms(
        self, pose: Pose, vx: float, vy: float
    ) -> tuple[float, float, float, float, float, list[float], list[float], list[float]]:
        """`_reduced_terms` at a Pose: (m11, m12, m22, n1, n2, R1[:, 0], R1[:, 1], q1')."""
        if self._dyn is None or self.masses is None:
            raise ValueError("reduced_dynamics needs the mechanism's MassModel")
        arms = tuple(
            (*d, c1, s1, c2, s2, se)
            for d, c1, s1, c2, s2, se in zip(
                self._dyn, pose.c1, pose.s1, pose.c2, pose.s2, pose.sin_elbow, strict=True
            )
        )
        return self._reduced_terms(self.masses.end_effector_mass, arms, vx, vy)

    def model_terms(
        self, x: float, y: float, vx: float, vy: float, angles: bool = True
    ) -> tuple[Pose, tuple[float, float, float], tuple[float, float], tuple[tuple[float, float], ...]]:
        """(pose, Mr, n, R1) at a state: what a model-based law or estimator linearises with
        (``angles=False``: the pose without its angles, see `inverse`).

        The last evaluation is kept (a pure memo, same results): the estimator's prediction in
        period k starts from the state the GPC linearised at in period k−1, so it costs nothing."""
        key = (x, y, vx, vy, angles)
        if key == self._model_key:
            return self._model_terms
        pose = self.inverse(x, y, angles)
        m11, m12, m22, n1, n2, r1x, r1y, _ = self._pose_terms(pose, vx, vy)  # R1 as `r1(pose)` has it
        terms = (pose, (m11, m12, m22), (n1, n2), tuple(zip(r1x, r1y, strict=True)))
        self._model_key, self._model_terms = key, terms
        return terms

    def dynamics_terms(
        self, x: float, y: float, vx: float, vy: float
    ) -> tuple[float, float, float, float, float, list[float], list[float], list[float]]:
        """What a forward-dynamics evaluation needs at (x, y, ẋ, ẏ), in one pass and without a Pose:
        (m11, m12, m22, n1, n2, R1[:, 0], R1[:, 1], q1') - `reduced_dynamics` and `r1` of `inverse(x, y)`.

        The trigonometry is done by rotation instead of angles: u(q1) is the unit vector B→P turned
        by the elbow angle (cosine from the law of cosines, sine = ±√(1 - cos²)), u(q2) = (P - E)/|P - E|.
        The same results as the Pose path to rounding (≈1e-15 relative); the same WorkspaceError checks."""
        if self._dyn is None or self.masses is None:
            raise ValueError("dynamics_terms needs the mechanism's MassModel")
        elbow = self.geometry.elbow
        min_se = self.min_sin_elbow
        sqrt = math.sqrt
        arms = []
        for i, ((bx, by, l1, l2, l1sq, l2sq, l1x2), dyn) in enumerate(zip(self._kin, self._dyn, strict=True)):
            dx, dy = x - bx, y - by
            r2 = dx * dx + dy * dy
            r = sqrt(r2)
            ca = (r2 + l1sq - l2sq) / (r * l1x2) if r > 0 else 2.0
            if not -1.0 < ca < 1.0:
                raise _out_of_reach(x, y, i, r, l1, l2)
            sa = elbow * sqrt(1.0 - ca * ca)
            ux, uy = dx / r, dy / r
            c1, s1 = ux * ca - uy * sa, uy * ca + ux * sa
            ex, ey = dx - l1 * c1, dy - l1 * s1  # P - E
            d = sqrt(ex * ex + ey * ey)
            c2, s2 = ex / d, ey / d
            se = s2 * c1 - c2 * s1
            if abs(se) < min_se:
                raise _too_singular(x, y, i, se, min_se)
            arms.append((*dyn, c1, s1, c2, s2, se))
        return _reduced_terms(self.masses.end_effector_mass, arms, vx, vy)

    def accel_ode(
        self, x: float, y: float, vx: float, vy: float, tau: tuple[float, ...] | list[float]
    ) -> tuple[float, float]:
        """Tool acceleration under arm-side drive torques τ (N·m), ODE form (2)."""
        m11, m12, m22, n1, n2, r1x, r1y, _ = self._pose_terms(self.inverse(x, y), vx, vy)
        f1, f2 = -n1, -n2
        for i in range(N_ARMS):
            f1 += r1x[i] * tau[i]
            f2 += r1y[i] * tau[i]
        det = m11 * m22 - m12 * m12
        return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det

    # ------------------------------------------------------------------ reference matrix forms
    def mass_matrix(self, pose: Pose) -> np.ndarray:
        """M(s), 10×10, for s = (x, y, q1_1..4, q2_1..4)."""
        if self._coef is None or self.masses is None:
            raise ValueError("mass_matrix needs the mechanism's MassModel")
        m = np.zeros((10, 10))
        m[0, 0] = m[1, 1] = self.masses.end_effector_mass
        for i in range(N_ARMS):
            a, b, c = self._coef[i]
            j1, j2 = 2 + i, 6 + i
            m[j1, j1], m[j2, j2] = a, c
            m[j1, j2] = m[j2, j1] = b * math.cos(pose.q1[i] - pose.q2[i])
        return m

    def velocity_forces(self, pose: Pose, sdot: np.ndarray) -> np.ndarray:
        """h(s, ṡ), 10: the Coriolis/centrifugal terms of Lagrange's equations (moved to g in eq. 1)."""
        h = np.zeros(10)
        if self._coef is None:
            raise ValueError("velocity_forces needs the mechanism's MassModel")
        for i in range(N_ARMS):
            b = self._coef[i][1]
            sd = math.sin(pose.q1[i] - pose.q2[i])
            h[2 + i] = b * sd * sdot[6 + i] ** 2
            h[6 + i] = -b * sd * sdot[2 + i] ** 2
        return h

    def constraint_jacobian(self, pose: Pose) -> np.ndarray:
        """Φ_s = ∂f/∂s, 8×10."""
        phi = np.zeros((8, 10))
        for i, (_bx, _by, l1, l2) in enumerate(self._arms):
            rows = slice(2 * i, 2 * i + 2)
            phi[rows, 0:2] = -np.eye(2)
            phi[rows, 2 + i] = (-l1 * pose.s1[i], l1 * pose.c1[i])
            phi[rows, 6 + i] = (-l2 * pose.s2[i], l2 * pose.c2[i])
        return phi

    def null_space_basis(self, pose: Pose) -> np.ndarray:
        """R, 10×2, with Φ_s·R = 0 and R_x = I (eq. 3)."""
        r = np.zeros((10, 2))
        r[0:2] = np.eye(2)
        r[2:6] = self.r1(pose)
        r[6:10] = self.r2(pose)
        return r

    def r_dot_times_v(self, pose: Pose, vx: float, vy: float) -> np.ndarray:
        """Ṙ·ẋ, 10 (the velocity product of eq. 3: s̈ = R·ẍ + Ṙ·ẋ)."""
        q1d, q2d = self.joint_rates(pose, vx, vy)
        out = np.zeros(10)
        for i, (_bx, _by, l1, l2) in enumerate(self._arms):
            wx = l1 * pose.c1[i] * q1d[i] ** 2 + l2 * pose.c2[i] * q2d[i] ** 2
            wy = l1 * pose.s1[i] * q1d[i] ** 2 + l2 * pose.s2[i] * q2d[i] ** 2
            se = pose.sin_elbow[i]
            out[2 + i] = (pose.c2[i] * wx + pose.s2[i] * wy) / (l1 * se)
            out[6 + i] = -(pose.c1[i] * wx + pose.s1[i] * wy) / (l2 * se)
        return out

    def accel_dae(
        self, x: float, y: float, vx: float, vy: float, tau: tuple[float, ...] | list[float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """DAE (1) solved for (s̈, λ):  M·s̈ - Φ_sᵀλ = g + T·u,  Φ_s·s̈ = -Φ̇_s·ṡ.  λ are the
        constraint forces (N) that close each arm on the tool point."""
        pose = self.inverse(x, y)
        sdot = self.null_space_basis(pose) @ np.array([vx, vy])
        m = self.mass_matrix(pose)
        phi = self.constraint_jacobian(pose)
        rhs_dyn = -self.velocity_forces(pose, sdot)
        rhs_dyn[2:6] += np.asarray(tau, dtype=float)
        rhs_con = np.zeros(8)
        for i, (_bx, _by, l1, l2) in enumerate(self._arms):
            q1d, q2d = sdot[2 + i], sdot[6 + i]
            rhs_con[2 * i] = l1 * pose.c1[i] * q1d**2 + l2 * pose.c2[i] * q2d**2
            rhs_con[2 * i + 1] = l1 * pose.s1[i] * q1d**2 + l2 * pose.s2[i] * q2d**2
        kkt = np.block([[m, -phi.T], [phi, np.zeros((8, 8))]])
        sol = np.linalg.solve(kkt, np.concatenate([rhs_dyn, rhs_con]))
        return sol[:10], sol[10:]

    def kinetic_energy(self, x: float, y: float, vx: float, vy: float) -> float:
        """½ẋᵀ(RᵀMR)ẋ (J)."""
        (m11, m12, m22), _, _ = self.reduced_dynamics(self.inverse(x, y), vx, vy)
        return 0.5 * (m11 * vx * vx + 2 * m12 * vx * vy + m22 * vy * vy)


def _out_of_reach(x: float, y: float, i: int, r: float, l1: float, l2: float) -> WorkspaceError:
    return WorkspaceError("reach", x, y, i, r, (l1, l2))


def _too_singular(x: float, y: float, i: int, se: float, min_se: float) -> WorkspaceError:
    return WorkspaceError("singular", x, y, i, se, (min_se,))


# ---------------------------------------------------------------------- the per-call kernels
# `Mechanism.inverse` and `Mechanism.forward` compute here, in functions numba compiles too (jit.py):
# plain floats, lists made inside, a status instead of an exception.  Their transcendental functions
# are the globals _atan2, _acos, _sincos - the C library's here; a Mechanism runs a copy that calls
# its own `functions` (`_kernels`).
_atan2, _acos, _sincos, _sqrt = LIBM.atan2, LIBM.acos, LIBM.sincos, math.sqrt
_REACH, _SINGULAR = 1, 2  # inverse_arms' statuses (0: solved)


def inverse_arms(
    x: float,
    y: float,
    kin: tuple[tuple[float, float, float, float, float, float, float], ...],
    elbow: int,
    min_se: float,
    angles: bool,
    passive: bool,
) -> tuple[
    int, int, float, list[float], list[float], list[float], list[float], list[float], list[float], list[float]
]:
    """`Mechanism.inverse`'s arithmetic: (status, arm, value, q1, q2, c1, s1, c2, s2, sin_elbow);
    status `_REACH` (value = the arm's distance to P) or `_SINGULAR` (value = its sin_elbow) names
    the first arm that fails, with what was solved before it."""
    q1s, q2s, c1s, s1s, c2s, s2s, ses = [0.0], [0.0], [0.0], [0.0], [0.0], [0.0], [0.0]
    for out in (q1s, q2s, c1s, s1s, c2s, s2s, ses):  # empty float lists (numba types them from [0.0])
        out.pop()
    for i in range(len(kin)):
        bx, by, l1, _l2, l1sq, l2sq, l1x2 = kin[i]
        dx, dy = x - bx, y - by
        r2 = dx * dx + dy * dy
        r = _sqrt(r2)
        ca = (r2 + l1sq - l2sq) / (r * l1x2) if r > 0 else 2.0
        if not -1.0 < ca < 1.0:
            return _REACH, i, r, q1s, q2s, c1s, s1s, c2s, s2s, ses
        sa = elbow * _sqrt(1.0 - ca * ca)
        ux, uy = dx / r, dy / r
        c1, s1 = ux * ca - uy * sa, uy * ca + ux * sa
        ex, ey = dx - l1 * c1, dy - l1 * s1  # P - E
        d = _sqrt(ex * ex + ey * ey)
        c2, s2 = ex / d, ey / d
        se = s2 * c1 - c2 * s1
        if abs(se) < min_se:
            return _SINGULAR, i, se, q1s, q2s, c1s, s1s, c2s, s2s, ses
        if angles:
            q1s.append(_atan2(dy, dx) + elbow * _acos(ca))
            if passive:
                q2s.append(_atan2(ey, ex))
        c1s.append(c1)
        s1s.append(s1)
        c2s.append(c2)
        s2s.append(s2)
        ses.append(se)
    return 0, 0, 0.0, q1s, q2s, c1s, s1s, c2s, s2s, ses


def forward_arms(
    q1: tuple[float, ...],
    x: float,
    y: float,
    arms: tuple[tuple[float, float, float, float], ...],
    tol: float,
    max_iter: int,
) -> tuple[float, float, list[float], int]:
    """`Mechanism.forward`'s arithmetic, started at (x, y): (x, y, residual per arm, iterations)."""
    elbows = []
    for i in range(len(arms)):
        bx, by, l1, l2 = arms[i]
        s, c = _sincos(q1[i])
        elbows.append((bx + l1 * c, by + l1 * s, l2))
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - the count is reported
        a11 = a12 = a22 = g1 = g2 = 0.0
        for ex, ey, l2 in elbows:
            dx, dy = x - ex, y - ey
            d = _sqrt(dx * dx + dy * dy)
            ux, uy = dx / d, dy / d
            r = d - l2
            a11 += ux * ux
            a12 += ux * uy
            a22 += uy * uy
            g1 += ux * r
            g2 += uy * r
        det = a11 * a22 - a12 * a12
        sx = (a22 * g1 - a12 * g2) / det
        sy = (a11 * g2 - a12 * g1) / det
        x -= sx
        y -= sy
        if sx * sx + sy * sy < tol * tol:
            break
    res = []
    for ex, ey, l2 in elbows:
        dx, dy = x - ex, y - ey
        res.append(_sqrt(dx * dx + dy * dy) - l2)
    return x, y, res, it


def _kernels(functions: ElementaryFunctions) -> tuple[Any, Any, Any, Any]:
    """(inverse_arms, forward_arms, forward_arms in Python, _reduced_terms) calling ``functions``:
    numba's, bit for bit the same, where it is installed (jit.py), for the firmware's own functions
    (the controller) and the C library's (the plant)."""
    python = _python_kernels(functions)
    compiled = jit.kinematics_kernels(functions, inverse_arms, forward_arms, _reduced_terms)
    if compiled is None:
        return python
    inverse, forward, reduced = compiled
    return inverse, forward, python[1], reduced


@functools.cache
def _python_kernels(functions: ElementaryFunctions) -> tuple[Any, Any, Any, Any]:
    names = {"_atan2": functions.atan2, "_acos": functions.acos, "_sincos": functions.sincos}
    forward = jit.rebound(forward_arms, names)
    return jit.rebound(inverse_arms, names), forward, forward, _reduced_terms


def _reduced_terms(
    me: float, arms: list[tuple[float, ...]], vx: float, vy: float
) -> tuple[float, float, float, float, float, list[float], list[float], list[float]]:
    """ODE (2)'s terms summed over the arms: Mr = me·I + Σ RᵢᵀMᵢRᵢ and n = Σ Rᵢᵀ(MᵢṘᵢẋ + hᵢ).

    `arms` holds per arm (l1, l2, a, b, c, cos q1, sin q1, cos q2, sin q2, sin(q2 - q1)); returns
    (m11, m12, m22, n1, n2, R1[:, 0], R1[:, 1], q1')."""
    m11, m12, m22, n1, n2 = me, 0.0, me, 0.0, 0.0
    r1x: list[float] = []
    r1y: list[float] = []
    q1d_all: list[float] = []
    for l1, l2, a, b, c, c1, s1, c2, s2, se in arms:
        # R_i = J_i^-1 rows (q1 row, q2 row)
        k1, k2 = l1 * se, l2 * se
        r11, r12 = c2 / k1, s2 / k1
        r21, r22 = -c1 / k2, -s1 / k2
        q1d = r11 * vx + r12 * vy
        q2d = r21 * vx + r22 * vy
        bc = b * (c1 * c2 + s1 * s2)  # b·cos(q1 - q2)
        bs = b * (s1 * c2 - c1 * s2)  # b·sin(q1 - q2)
        # M_i R_i (2x2)
        mr11, mr12 = a * r11 + bc * r21, a * r12 + bc * r22
        mr21, mr22 = bc * r11 + c * r21, bc * r12 + c * r22
        m11 += r11 * mr11 + r21 * mr21
        m12 += r11 * mr12 + r21 * mr22
        m22 += r12 * mr12 + r22 * mr22
        # Ṙ_i ẋ = J_i^-1 (l1 u1 q1'^2 + l2 u2 q2'^2)
        wx = l1 * c1 * q1d * q1d + l2 * c2 * q2d * q2d
        wy = l1 * s1 * q1d * q1d + l2 * s2 * q2d * q2d
        cq1 = r11 * wx + r12 * wy
        cq2 = r21 * wx + r22 * wy
        # M_i Ṙ_i ẋ + h_i, h = (b sin(q1-q2) q2'^2, -b sin(q1-q2) q1'^2)
        f1 = a * cq1 + bc * cq2 + bs * q2d * q2d
        f2 = bc * cq1 + c * cq2 - bs * q1d * q1d
        n1 += r11 * f1 + r21 * f2
        n2 += r12 * f1 + r22 * f2
        r1x.append(r11)
        r1y.append(r12)
        q1d_all.append(q1d)
    return m11, m12, m22, n1, n2, r1x, r1y, q1d_all
