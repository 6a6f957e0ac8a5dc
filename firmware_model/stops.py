"""Why the firmware stopped the drives: a stop as data (`Stop`: a code and the values behind it) and
the one function that words it (`Stop.reason`).

The checks of the cycle return a `Stop` (or None); the C firmware fills the same fields in its state
struct, and the host words both with `Stop.reason`, so that the stop reasons of the model and of the
C are the same text.  `StopCode.fault` says which mode a stop puts the controller in: FAULT when a
drive does not do what it must, QUICK_STOP when the controller stopped for what it measured or
missed (cycle.Mode).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from .cia402 import NmtState, PowerState
from .mechanism import WorkspaceError

__all__ = ["FOLLOWING_ERROR", "NO_STATE", "Stop", "StopCode"]

#: First words of the following-error stop reason, so that a report or a test can tell it apart.
FOLLOWING_ERROR = "following error"
NO_STATE = -1  # a drive state not known (no TPDO1 this period, or a pattern CiA 402 does not define)


class StopCode(IntEnum):
    """What stopped the drives (the C firmware's FW_STOP_* carry the same numbers)."""

    EMCY = 1  # drive, ints[0] = error code
    LEFT_ENABLED = 2  # drive, ints[0] = its power state (NO_STATE: unknown)
    LEFT_NMT = 3  # drive, ints[0] = the NMT state its heartbeat reported
    ENABLE_TIMEOUT = 4  # ints[0] = periods, states = the drives' power states
    BOOT = 5  # text: the boot-up's own message
    HEARTBEAT_LOST = 6  # drive, ints = (periods without one, consumer time in periods)
    TPDO1_MISSING = 7  # drive, ints[0] = consecutive periods
    ENCODER_JUMP = 8  # drive, ints = (increments, periods), reals[0] = the limit (increments)
    FORWARD_RESIDUAL = 9  # drive = the arm with the largest residual, reals = (residual, limit) m
    WORKSPACE = 10  # reals = (x, y) m
    SINGULAR = 11  # workspace: the measured tool point near a singularity
    PREDICTION = 12  # workspace: the predicted tool state (a period without feedback)
    REFERENCE = 13  # workspace: the reference (or the law's linearisation point)
    FOLLOWING_ERROR = 14  # ints = (periods beyond, time out), reals = (error, window, Ts)
    EXTERNAL = 15  # text: a stop asked for from outside the cycle (the driver, an operator)

    @property
    def fault(self) -> bool:
        """A drive fault (mode FAULT) rather than the controller's own stop (QUICK_STOP)."""
        return self <= StopCode.BOOT


_WORKSPACE_PREFIX = {
    StopCode.SINGULAR: "tool estimate near a singularity",
    StopCode.PREDICTION: "predicted tool state leaves the workspace",
    StopCode.REFERENCE: "reference unreachable",
}


@dataclass(frozen=True)
class Stop:
    """One stop: its code and the values its reason names (`drive` 1-based, 0 for none)."""

    code: StopCode
    drive: int = 0
    ints: tuple[int, ...] = ()
    reals: tuple[float, ...] = ()
    states: tuple[int, ...] = ()
    workspace: WorkspaceError | None = None
    text: str = ""

    @classmethod
    def from_workspace(cls, code: StopCode, exc: WorkspaceError) -> Stop:
        return cls(code, exc.arm + 1, workspace=exc)

    @property
    def reason(self) -> str:
        """The stop reason as the status, the summary and the recording's meta give it."""
        c, i, r, d = self.code, self.ints, self.reals, self.drive
        if c is StopCode.EMCY:
            return f"drive {d} reported EMCY 0x{i[0]:04X}"
        if c is StopCode.LEFT_ENABLED:
            return f"drive {d} left operation enabled ({_power_name(i[0], 'unknown')})"
        if c is StopCode.LEFT_NMT:
            name = NmtState(i[0]).name if i[0] in NmtState._value2member_map_ else f"0x{i[0]:02X}"
            return f"drive {d} left NMT operational (heartbeat: {name.lower()})"
        if c is StopCode.ENABLE_TIMEOUT:
            waiting = [
                f"drive {k + 1}: {_power_name(s, 'no TPDO1')}"
                for k, s in enumerate(self.states)
                if s != PowerState.OPERATION_ENABLED
            ]
            return f"enable timeout after {i[0]} periods ({'; '.join(waiting)})"
        if c is StopCode.BOOT or c is StopCode.EXTERNAL:
            return self.text
        if c is StopCode.HEARTBEAT_LOST:
            return f"drive {d}: heartbeat lost (none for {i[0]} periods; consumer time {i[1]} periods)"
        if c is StopCode.TPDO1_MISSING:
            return f"drive {d}: TPDO1 missing for {i[0]} periods"
        if c is StopCode.ENCODER_JUMP:
            return (
                f"drive {d}: encoder jump of {i[0]} increments in {i[1]} period{'s' if i[1] > 1 else ''} "
                f"(more than the mechanism can move: {r[0]:.0f})"
            )
        if c is StopCode.FORWARD_RESIDUAL:
            return (
                f"encoder fault: the four positions disagree by {r[0] * 1e3:.2f} mm "
                f"(forward-kinematics residual; limit {r[1] * 1e3:.2f} mm, largest on arm {d}): "
                "a stuck or slipping encoder"
            )
        if c is StopCode.WORKSPACE:
            return f"tool estimate ({r[0]:.4f}, {r[1]:.4f}) m is outside the workspace"
        if c is StopCode.FOLLOWING_ERROR:
            e, window, ts = r
            over, periods = i
            return (
                f"{FOLLOWING_ERROR}: the tool is {e * 1e3:.2f} mm from the reference, beyond the "
                f"{window * 1e3:.2f} mm window for {over} periods "
                f"({over * ts * 1e3:.0f} ms; time out {periods * ts * 1e3:.0f} ms)"
            )
        return f"{_WORKSPACE_PREFIX[c]}: {self.workspace}"


def _power_name(state: int, unknown: str) -> str:
    return PowerState(state).name if state in PowerState._value2member_map_ else unknown
