"""The plant: the *true* (inaccurate) mechanism moved by four drive torques, at a fixed step.

State is the independent coordinate x and its rate (the ODE form (2) keeps the arms closed on the
tool point exactly, so nothing drifts).  Each control period the four arm-side torques are held
(zero-order hold, as a drive applies its latched target) and the ODE is integrated with a fixed
number of classical RK4 steps: deterministic, no adaptive step, no wall clock.

Cost.  Each RK4 step evaluates the acceleration four times, each with `Mechanism.dynamics_terms`,
the fused form of inverse kinematics + reduced dynamics + R1 that builds no Pose and computes no
angles (reusing the pose kept for the encoders for the first one measured no faster).  The full
Pose is computed once per period, at the end of the step, for the encoders.  The internal torque
(read by the loop every period and by the rig's telemetry) is computed once per state.  With numba
installed the RK4 period runs compiled (`plant_kernel`, the same bits; ``REDPAR_HIL_JIT=0`` or
``plant.compiled = False`` switches it off).

Gear backlash (``[robot.drive] backlash`` > 0, `backlash`): each motor is its own inertia inside its
gear's play and drives its arm only from a flank; the encoders read the motors.  That model and its
integration (RK4 cut at every contact switch, impacts) are `rig.backlash`, one source for both
paths.  With no backlash the plant is the rigid model above, operation for operation as before.

Holding brakes (`brakes`, set by the rig): two or more closed brakes hold the mechanism (they lock
two arms, which fixes the tool point); the plant then stands still whatever the drives do (a
holding brake holds more than the drives can make).  One closed brake alone is not modelled as
holding: it would leave a one-degree-of-freedom motion, and the rig closes a brake only at rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from firmware_model.mechanism import Mechanism, Pose, WorkspaceError
from firmware_model.projection import unproductive

from ..config import Friction, RobotConfig
from . import backlash as backlash_model
from . import plant_kernel


@dataclass
class PlantState:
    """What the plant integrates: tool point (m), tool velocity (m/s), simulated time (s)."""

    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    t: float = 0.0


class Plant:
    """The true mechanism with its drive-side effects: gear (torques are arm side here), torque
    saturation, viscous and Coulomb friction."""

    def __init__(
        self,
        mechanism: Mechanism,
        friction: Friction,
        arm_torque_limit: float,
        period: float,
        substeps: int = 1,
        start: tuple[float, float] = (0.0, 0.0),
        backlash: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0),
        restitution: float = 0.0,
    ):
        self.mechanism = mechanism
        self.friction = friction
        self.arm_torque_limit = arm_torque_limit
        self.period = period
        self.substeps = substeps
        self.state = PlantState(start[0], start[1])
        self.applied = [0.0, 0.0, 0.0, 0.0]  # arm-side torques after saturation, N·m
        self._pose = mechanism.inverse(*start)
        self._internal: list[float] | None = None  # internal_torque() of the current pose and torques
        self._kernel: plant_kernel.PlantKernel | None = None
        self.compiled = plant_kernel.available()  # use the numba step (same bits) when there is one
        self._brakes: tuple[bool, ...] = (False, False, False, False)
        self._held = False  # two or more brakes closed: the mechanism stands still
        self.backlash = tuple(float(b) for b in backlash)
        self._bl: backlash_model.BacklashKernel | None = None
        self._bl_params: np.ndarray | None = None
        if any(b > 0 for b in self.backlash):
            # motors start free in the middle of their play, at rest
            self._bl_state = np.array([start[0], start[1], 0.0, 0.0, *([0.0] * 8)])
            self.contact = np.zeros(4)  # +1 / -1: on that flank, 0: free in the play
            self.last_flank = np.zeros(4)  # the flank each drive last touched (0: none yet)
            self.flank_changes = np.zeros(4, dtype=np.int64)
            self.tally = np.zeros(3)  # flank impacts, separations, energy the impacts dissipated (J)
            self._bl_params = backlash_model.params(mechanism, friction, self.backlash, restitution)
        elif self.compiled:  # compile (or load the cached machine code) now, not in the first period
            self._kernel = plant_kernel.PlantKernel(mechanism, friction)
            self._kernel.warm_up(start, period / substeps, substeps)

    @classmethod
    def from_config(cls, robot: RobotConfig, start: tuple[float, float] = (0.0, 0.0)) -> Plant:
        return cls(
            robot.true_mechanism(),
            robot.friction,
            robot.drive.arm_torque_limit,
            robot.period,
            robot.plant_substeps,
            start,
            robot.true_backlash,
            robot.backlash_restitution,
        )

    # ------------------------------------------------------------------ integration
    def _accel_function(self) -> Callable[[float, float, float, float], tuple[float, float]]:
        """Tool acceleration at (x, y, ẋ, ẏ): ẍ = Mr⁻¹(R1ᵀτ − n) with the applied torques less the
        drive friction, τ = applied − viscous·q1' − Coulomb·tanh(q1'/band) per drive; the mechanism,
        friction and torques bound (one closure per step)."""
        terms = self.mechanism.dynamics_terms
        fr = self.friction
        visc, coul, band = fr.viscous, fr.coulomb, fr.velocity_band
        applied = self.applied
        tanh = math.tanh

        def accel(x: float, y: float, vx: float, vy: float) -> tuple[float, float]:
            m11, m12, m22, n1, n2, r1x, r1y, q1d = terms(x, y, vx, vy)
            f1, f2 = -n1, -n2
            for rx, ry, w, t in zip(r1x, r1y, q1d, applied, strict=True):
                tau = t - visc * w - coul * tanh(w / band)
                f1 += rx * tau
                f2 += ry * tau
            det = m11 * m22 - m12 * m12
            return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det

        return accel

    def step(self, arm_torques: tuple[float, ...] | list[float]) -> None:
        """Advance one control period holding the given arm-side torques (saturated here)."""
        lim = self.arm_torque_limit
        self.applied = [min(lim, max(-lim, float(t))) for t in arm_torques]
        self._internal = None
        s = self.state
        h = self.period / self.substeps
        x, y, vx, vy = s.x, s.y, s.vx, s.vy
        if self._held:  # by the brakes
            s.vx = s.vy = 0.0
            if self.has_backlash:
                self._bl_state[2:4] = 0.0
                self._bl_state[8:12] = 0.0
            s.t += self.period
            return
        if self.has_backlash:
            self._backlash_step(h)
            return
        if self.compiled:
            k = self._kernel
            if k is None or k.mechanism is not self.mechanism or k.friction is not self.friction:
                k = self._kernel = plant_kernel.PlantKernel(self.mechanism, self.friction)
            status, nx, ny, nvx, nvy = k.step(x, y, vx, vy, self.applied, h, self.substeps)
            if status == 0:  # else: the Python path below meets the same state and raises
                self._advance_to(nx, ny, nvx, nvy)
                return
        acc = self._accel_function()
        for _ in range(self.substeps):
            a1x, a1y = acc(x, y, vx, vy)
            v2x, v2y = vx + 0.5 * h * a1x, vy + 0.5 * h * a1y
            a2x, a2y = acc(x + 0.5 * h * vx, y + 0.5 * h * vy, v2x, v2y)
            v3x, v3y = vx + 0.5 * h * a2x, vy + 0.5 * h * a2y
            a3x, a3y = acc(x + 0.5 * h * v2x, y + 0.5 * h * v2y, v3x, v3y)
            v4x, v4y = vx + h * a3x, vy + h * a3y
            a4x, a4y = acc(x + h * v3x, y + h * v3y, v4x, v4y)
            x += h / 6.0 * (vx + 2 * v2x + 2 * v3x + v4x)
            y += h / 6.0 * (vy + 2 * v2y + 2 * v3y + v4y)
            vx += h / 6.0 * (a1x + 2 * a2x + 2 * a3x + a4x)
            vy += h / 6.0 * (a1y + 2 * a2y + 2 * a3y + a4y)
        self._advance_to(x, y, vx, vy)

    @property
    def brakes(self) -> tuple[bool, ...]:
        """The closed holding brakes, per drive (the rig sets them; module docstring)."""
        return self._brakes

    @brakes.setter
    def brakes(self, closed: tuple[bool, ...]) -> None:
        self._brakes = tuple(closed)
        self._held = sum(self._brakes) >= 2

    @property
    def has_backlash(self) -> bool:
        """Whether the gears have play (the backlash model runs), else the rigid model."""
        return self._bl_params is not None

    def _backlash_step(self, h: float) -> None:
        """One period of the backlash model (rig.backlash), compiled when `compiled`."""
        kernel = self._bl
        if kernel is None or kernel.compiled != self.compiled:
            assert self._bl_params is not None
            kernel = self._bl = backlash_model.BacklashKernel(self._bl_params, self.compiled)
        s = self.state
        z = self._bl_state.copy()
        z[0], z[1], z[2], z[3] = s.x, s.y, s.vx, s.vy
        c, flank, changes = self.contact.copy(), self.last_flank.copy(), self.flank_changes.copy()
        tally = self.tally.copy()
        status = kernel.step(z, c, np.array(self.applied), h, self.substeps, flank, changes, tally)
        if status:
            if status in (1, 2):
                raise WorkspaceError(
                    f"tool point near ({z[0]:.6f}, {z[1]:.6f}) m: an arm of the true mechanism is out "
                    "of reach or too close to a singularity within this plant step"
                )
            if status == 4:
                raise ArithmeticError(
                    f"backlash: more than {backlash_model.MAX_EVENTS} contact switches in one plant step"
                )
            raise ArithmeticError("backlash: the plant step failed (a division by zero)")
        if not np.isfinite(z).all():
            raise ArithmeticError(f"backlash: the plant state is not finite: {z.tolist()}")
        self._advance_to(float(z[0]), float(z[1]), float(z[2]), float(z[3]))
        self._bl_state, self.contact, self.last_flank, self.flank_changes = z, c, flank, changes
        self.tally = tally

    def kinetic_energy(self) -> float:
        """Kinetic energy of the plant (J): the mechanism, with each motor in its play on its own."""
        s = self.state
        if not self.has_backlash:
            return self.mechanism.kinetic_energy(s.x, s.y, s.vx, s.vy)
        j = self.mechanism.masses.rotor_inertia_at_arm
        arms = replace(self.mechanism.masses, rotor_inertia_at_arm=0.0)
        e = Mechanism(self.mechanism.geometry, arms, self.mechanism.min_sin_elbow).kinetic_energy(
            s.x, s.y, s.vx, s.vy
        )
        return e + 0.5 * j * float(np.dot(self._bl_state[8:12], self._bl_state[8:12]))

    def _advance_to(self, x: float, y: float, vx: float, vy: float) -> None:
        """Take the integrated state, its pose computed first: a tool point out of reach or not
        finite raises WorkspaceError and leaves the plant where it was (state and pose agree)."""
        pose = self.mechanism.inverse(x, y)
        s = self.state
        s.x, s.y, s.vx, s.vy = x, y, vx, vy
        s.t += self.period
        self._pose = pose

    # ------------------------------------------------------------------ what the rig reads
    @property
    def pose(self) -> Pose:
        return self._pose

    def drive_angles(self) -> tuple[float, ...]:
        """The four motor angles at the arm side (rad) - what the encoders read (before quantisation
        and their zero offsets): the arm angles q1, plus each motor's place in its play."""
        if self.has_backlash:
            d = self._bl_state[4:8]
            return tuple(q + float(v) for q, v in zip(self._pose.q1, d, strict=True))
        return self._pose.q1

    def drive_rates(self) -> list[float]:
        """The four motor rates at the arm side (rad/s): the arm rates q1' (with backlash, a motor
        free in its play has its own)."""
        if self.has_backlash:
            return [float(v) for v in self._bl_state[8:12]]
        return self.mechanism.joint_rates(self._pose, self.state.vx, self.state.vy)[0]

    def arm_torques(self) -> list[float]:
        """The torques the drives put on their arms (N·m): the applied ones, or with backlash 0 for a
        motor free in its play."""
        if self.has_backlash:
            return [t if c else 0.0 for t, c in zip(self.applied, self.contact, strict=True)]
        return self.applied

    def internal_torque(self) -> list[float]:
        """The part of the torques on the arms in the null space of A = R1ᵀ (true mechanism), N·m."""
        if self._internal is None:
            self._internal = unproductive(self.mechanism.r1(self._pose), self.arm_torques())
        return list(self._internal)

    def internal_torque_norm(self) -> float:
        return math.sqrt(sum(t * t for t in self.internal_torque()))

    def constraint_forces(self) -> list[float]:
        """λ of the DAE (1) at the current state and applied torques (N), 8 values (x, y per arm)."""
        s = self.state
        _, lam = self.mechanism.accel_dae(s.x, s.y, s.vx, s.vy, self.arm_torques())
        return [float(v) for v in lam]
