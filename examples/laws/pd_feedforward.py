"""A user's own control law, written outside the project: PD per drive with a computed-torque
feedforward from the nominal model (docs/LAWS.md walks through it).

    u_i = Kp·(q1d_i − q1_i) + Kd·(q̇1d_i − q̇1_i) + u_ff_i,   u_ff = R1(R1ᵀR1)⁻¹(Mr·ẍd + n) + τ_f(q̇1d)

q1d, q̇1d: the drive angles and rates of the desired tool point from the nominal inverse kinematics;
Mr, n, R1: the reduced model of ODE (2) at the desired state; τ_f: the drives' nominal friction.
The feedforward supplies what the tool's motion needs, so the PD only corrects what the model
misses - here the inaccurate geometry.  No integral: no S-channels, nothing to wind up.

Arithmetic: float64 in "float" mode; in "fixed" mode every torque is rounded to float32 (the
target's single-precision FPU) before the firmware quantises it to the wire's per-mille.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_model.laws.base import LawContext, LawInput, LawOutput, Reference
from firmware_model.projection import as_float64, redistribute, to_float32


@dataclass(frozen=True)
class PDFeedforwardSettings:
    """The keys of the run file's [controller.pd_feedforward] table (arm side SI)."""

    kp: float = 3000.0  # N·m/rad
    kd: float = 40.0  # N·m·s/rad
    feedforward: bool = True  # the computed-torque term; false: plain PD
    friction_feedforward: bool = True  # the drives' nominal friction at the desired joint rates

    def __post_init__(self) -> None:
        if not self.kp > 0:
            raise ValueError(f"kp must be > 0 N·m/rad, got {self.kp}")
        if self.kd < 0:
            raise ValueError(f"kd must be >= 0 N·m·s/rad, got {self.kd}")


class PDFeedforward:
    """PD on the four drive angles plus the nominal model's computed torque."""

    name = "pd_feedforward"  # its TOML table [controller.pd_feedforward] and its label everywhere
    Settings = PDFeedforwardSettings
    n_tuning_parameters = 2  # kp, kd
    uses_estimate = False  # works on the encoders; the cycle need not run its state estimator
    has_s_channels = False  # no integrator: the dashboard shows n/a for the S-channels

    def __init__(self, context: LawContext, settings: PDFeedforwardSettings):
        self.mechanism = context.mechanism
        self.scaling = context.scaling
        self.friction = context.friction
        self.period = context.period
        self.settings = settings
        self._rnd = to_float32 if context.arithmetic == "fixed" else as_float64
        self._prev_q: tuple[float, ...] | None = None  # drive angles (rad) at period _prev_k
        self._prev_k = 0

    def reset(self) -> None:
        self._prev_q = None

    def step(self, inp: LawInput, reference: Reference) -> LawOutput:
        (xd, yd), (vxd, vyd), (axd, ayd) = reference.sample(inp.k)
        mech, s = self.mechanism, self.settings
        pose_d, (m11, m12, m22), (n1, n2), r1 = mech.model_terms(xd, yd, vxd, vyd)
        qd_rate, _ = mech.joint_rates(pose_d, vxd, vyd)
        q = tuple(self.scaling.arm_angle(c) for c in inp.q_inc)  # rad at the arm
        prev = self._prev_q if self._prev_q is not None else q  # first period: no derivative kick
        dt = max(1, inp.k - self._prev_k) * self.period  # a period without TPDO1 is skipped: k jumps
        self._prev_q, self._prev_k = q, inp.k
        q_rate = [(a - b) / dt for a, b in zip(q, prev, strict=True)]
        ff = [0.0] * 4
        if s.feedforward:
            force = (m11 * axd + m12 * ayd + n1, m12 * axd + m22 * ayd + n2)  # Mr·ẍd + n, N
            ff = redistribute(r1, force)
        if s.friction_feedforward:
            ff = [u + self.friction.torque(w) for u, w in zip(ff, qd_rate, strict=True)]
        rnd = self._rnd
        torque = tuple(
            rnd(s.kp * (pose_d.q1[i] - q[i]) + s.kd * (qd_rate[i] - q_rate[i]) + ff[i]) for i in range(4)
        )
        return LawOutput(torque=torque, x_des=(xd, yd))  # no S-channels: s_channel stays zero
