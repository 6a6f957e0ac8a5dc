"""The firmware cycle: received frames in, frames to send out, once per control period.

Each period has two entry points, as the target's two interrupts would:

- `start_period()` at the period boundary (timer interrupt): SYNC, plus NMT start at boot and the
  controller heartbeat.  The drives latch their encoders on this SYNC.
- `finish_period(frames)` once the drives have answered (TPDO1 complete or deadline), in named
  stages - the C firmware (firmware/) has the same stages, and tests compare them one by one:
  **decode** (frames → `Feedback`, fields bound by DBC signal name) → **react** (EMCY, heartbeats,
  statuswords) → **checks** (one function each: `check_drive_states`, `check_encoder_jump`,
  `check_forward_residual`, `check_workspace`, following error) around **measure** (forward
  kinematics) → **estimate** → **control** (the law) → **encode**: four RPDO1 (controlword + target
  torque) and, every n-th period, the telemetry frames.  The drives apply these torques at the next
  SYNC.  A check that fails returns a `stops.Stop`: the stop reason is data, worded in one place.

Start-up over the wire: the boot-up of the drives (`boot.BootMaster`, CiA 302 style: NMT reset,
boot-ups, identity, mode, PDO mapping, SYNC cycle and heartbeats over SDO, NMT start; a drive that
does not answer or refuses stops the run before it starts) → per drive shutdown, switch on, enable
operation as its statusword advances → cyclic phase once all four report "operation enabled" (with
a timeout).  Without a boot configuration the firmware broadcasts NMT start and enables drives
someone else configured.  Heartbeats are consumed (boot configuration `heartbeat_timeout_ms`): a
drive silent longer than that, or one whose heartbeat reports it left NMT operational during the
cyclic phase, quick-stops all drives.
Reactions: a missing TPDO1 is never replaced by stale data - the command is held for at most
`max_missing` periods (0: quick stop at the first miss) while the state estimate is propagated
with the model alone, then all drives quick-stop; a drive fault (statusword or EMCY), an encoder
jump beyond what the mechanism can move in the periods since the last position, four encoder
readings that no tool point explains (forward-kinematics residual above `max_forward_residual`:
a stuck or slipping encoder), a tool estimate outside the workspace or near a singularity, or a
following error (the measured tool point beyond `following_error_window` of the reference for
more than `following_error_periods` periods, supervision.py) quick-stops all drives.  Only an
explicit `fault_reset()` leaves the stopped state.  Frames with
an unknown COB-ID - or with one of the controller's own, which only another party can have sent -
are counted in `foreign_frames`, undecodable ones in `rejected_frames`; a drive reporting its
internal torque limit (statusword bit 11) is counted per drive in `torque_limited`.

Frames are (arbitration_id, payload) pairs: no python-can here, no threads, no wall clock.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum

from .boot import BootConfig, BootMaster
from .cia402 import SW_INTERNAL_LIMIT, Controlword, NmtCommand, NmtState, PowerState, decode_statusword
from .codec import FrameCodec, FrameError, MessageSet, value_table
from .estimator import ToolStateEstimator
from .fixed_point import OverflowCounter
from .friction import FrictionModel
from .laws.base import ControlLaw, LawInput, LawOutput, Reference
from .mechanism import ForwardResult, Mechanism, WorkspaceError
from .stops import NO_STATE, Stop, StopCode
from .supervision import FollowingErrorMonitor
from .units import DriveScaling

Frame = tuple[int, bytes]

# the controlword that moves a drive in each power state one step towards operation enabled
_ENABLE_STEP = {
    PowerState.SWITCH_ON_DISABLED: Controlword.SHUTDOWN,
    PowerState.READY_TO_SWITCH_ON: Controlword.SWITCH_ON,
    PowerState.SWITCHED_ON: Controlword.ENABLE_OPERATION,
    PowerState.OPERATION_ENABLED: Controlword.ENABLE_OPERATION,
}


_STATE = value_table("CTRL_STATUS", "state")  # the DBC's value tables: name -> raw value
LAW_IDS = value_table("CTRL_STATUS", "law")  # law name -> CTRL_STATUS.law of the laws the DBC lists
OTHER_LAW_ID = LAW_IDS.pop("other")  # any other law (a user's own: docs/LAWS.md)


class Mode(IntEnum):
    """Controller state, as CTRL_STATUS.state carries it (values from the DBC's value table).

    QUICK_STOP: the controller stopped the drives for what it measured or missed (TPDO1 missing,
    heartbeat lost, encoder plausibility, workspace, reference, following error); FAULT: a drive
    does not do what it must (EMCY, its statusword left operation enabled, its heartbeat left NMT
    operational, it did not enable in time, the boot-up failed).  Both send quick stop to every
    drive; only `fault_reset()` leaves them."""

    INIT = _STATE["init"]
    ENABLING = _STATE["enabling"]
    RUNNING = _STATE["running"]
    QUICK_STOP = _STATE["quick_stop"]
    FAULT = _STATE["fault"]


# The members the per-period checks compare with, as module constants: in CPython 3.11 an enum class
# attribute (Mode.RUNNING) goes through EnumType's attribute hook, ≈ 900 machine instructions against
# ≈ 30 for a global (callgrind), and start_period/finish_period/_run read ten a period.
_INIT, _ENABLING, _RUNNING = Mode.INIT, Mode.ENABLING, Mode.RUNNING
_OPERATION_ENABLED = PowerState.OPERATION_ENABLED
_CW_ENABLE_OPERATION = Controlword.ENABLE_OPERATION


@dataclass(frozen=True)
class FirmwareSettings:
    """Cycle parameters (periods are control periods)."""

    telemetry_divider: int = 20  # telemetry frames every n-th period
    heartbeat_periods: int = 500  # controller heartbeat every n periods (1 s at 2 ms)
    enable_timeout: int = 250  # periods to reach "operation enabled" on all drives
    max_missing: int = 2  # consecutive periods a TPDO1 may be missing (command held) before quick stop
    max_joint_speed: float = 20.0  # rad/s at the arm: a larger jump between two TPDO1 is an encoder fault
    workspace_half_width: float = 0.08  # m: an estimate outside |x|,|y| <= this (plus margin) stops
    workspace_margin: float = 0.01  # m
    max_forward_residual: float = 0.0  # m: encoders no tool point explains -> encoder fault (0 = off)
    following_error_window: float = 0.005  # m: |x_des - x_meas| beyond this ... (0 = off; supervision.py)
    following_error_periods: int = 10  # ... for more than this many periods (20 ms at 2 ms) -> quick stop
    implementation: str = "model"  # "model": this cycle; "c": the C firmware (native.CFirmware)


@dataclass
class Feedback:
    """One period's frames, decoded (the decode stage): per drive the TPDO1's statusword and
    position (None: no valid TPDO1 this period), and the EMCY and heartbeat events in frame order."""

    statusword: list[int | None] = field(default_factory=lambda: [None, None, None, None])
    position: list[int | None] = field(default_factory=lambda: [None, None, None, None])
    events: list[tuple[str, int, int]] = field(default_factory=list)  # ("emcy"|"heartbeat", drive, value)


@dataclass
class FirmwareStatus:
    """Everything the cycle keeps between periods, inspectable by tests and the dashboard."""

    mode: Mode = Mode.INIT
    periods: int = 0  # periods since boot (a count; CTRL_STATUS.cycle carries it modulo 65536)
    k: int = 0  # reference index (periods in the cyclic phase)
    enable_periods: int = 0
    missing: list[int] = field(default_factory=lambda: [0, 0, 0, 0])  # consecutive misses per drive
    missing_total: int = 0
    rejected_frames: int = 0
    foreign_frames: int = 0
    overruns: int = 0
    torque_limited: list[int] = field(default_factory=lambda: [0, 0, 0, 0])  # periods with bit 11
    stop: Stop | None = None  # why the drives were stopped (None while not stopped)
    stop_reason: str = ""  # the same in words (stop.reason)
    drive_states: list[PowerState | None] = field(default_factory=lambda: [None] * 4)
    q_inc: tuple[int, ...] | None = None  # last valid encoder counts
    command: tuple[int, ...] = (0, 0, 0, 0)  # last target torques sent (‰)
    last_output: LawOutput | None = None
    x_meas: tuple[float, float] = (0.0, 0.0)
    x_est: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    forward_residual: float = 0.0
    boot_periods: int = 0  # periods the boot-up of the drives took (before the enable sequence)


class Firmware:
    """The controller: start-up, cyclic control, telemetry, fault reactions."""

    def __init__(
        self,
        messages: MessageSet,
        law: ControlLaw,
        reference: Reference,
        mechanism: Mechanism,
        scaling: DriveScaling,
        period: float,
        settings: FirmwareSettings | None = None,
        precision: str = "float32",
        counter: OverflowCounter | None = None,
        friction: FrictionModel | None = None,
        boot: BootConfig | None = None,
    ):
        self.law = law
        self.reference = reference
        self.mechanism = mechanism
        self.scaling = scaling
        self.period = period  # Ts, s (status.periods counts them)
        self.settings = settings or FirmwareSettings()
        self.counter = counter if counter is not None else OverflowCounter()
        # friction: the drives' nominal friction, subtracted in the estimator's prediction (GPC)
        self.estimator = ToolStateEstimator(mechanism, period, precision=precision, friction=friction)
        self._estimate = getattr(law, "uses_estimate", True)  # a law that does not say gets one
        self._pose_angles = getattr(law, "uses_pose_angles", True)  # LawInput.pose with its angles
        self.status = FirmwareStatus()
        self._sync_counter = 0
        self._q_age = 1  # periods between the last valid positions and the next ones
        self._fault_reset_pending = False
        # the enable sequence's last controlword per drive: held through a period without its TPDO1
        # (a late bus), rather than sending it back to SHUTDOWN
        self._enable_words: list[int] = [Controlword.SHUTDOWN] * 4
        # u_{k-2}, N·m: the command that acted during the period that just ended (the estimator's
        # prediction uses it); u_{k-1}, the one in flight during this period, is status.command
        self._u_acted = (0.0, 0.0, 0.0, 0.0)
        m = messages
        self._messages = messages
        self.boot = BootMaster(boot, messages) if boot is not None else None
        self._boot_ids = (
            frozenset(nd.client.response_id for nd in self.boot.nodes) if self.boot else frozenset()
        )
        # heartbeat consumer: periods of silence tolerated per drive (0: off); period of the last one
        hb_ms = boot.heartbeat_timeout_ms if boot is not None else 0
        self._hb_timeout = math.ceil(hb_ms * 1e-3 / period - 1e-9) if hb_ms else 0
        self._hb_last: list[int | None] = [None, None, None, None]
        # encode: every field by its DBC signal name
        self._nmt = m.frame("NMT")
        self._nmt_pack = self._nmt.packer("command", "node_id")
        self._sync = m.frame("SYNC")
        self._sync_pack = self._sync.packer("counter")
        self._rpdo = [m.frame(f"RPDO1_DRIVE{i}") for i in range(1, 5)]
        self._rpdo_pack = [(c.frame_id, c.packer("controlword", "target_torque")) for c in self._rpdo]
        self._heartbeat = m.frame("HEARTBEAT_CONTROLLER")
        self._heartbeat_pack = self._heartbeat.packer("nmt_state")
        self._telemetry = tuple(
            _TelemetryEncoder(m.frame(name)) for name in ("CTRL_SCHANNEL", "CTRL_TRACKING", "CTRL_STATUS")
        )
        law_table = {**LAW_IDS, "other": OTHER_LAW_ID}
        for name, table in (("state", {m.name.lower(): m.value for m in Mode}), ("law", law_table)):
            if m.frame("CTRL_STATUS").signal(name).values != table:
                raise FrameError(
                    f"{m.path}: the value table of CTRL_STATUS.{name} is not the default DBC's ({table})"
                )
        self.law_id = LAW_IDS.get(law.name, OTHER_LAW_ID)  # CTRL_STATUS.law
        # decode: COB-ID -> (kind, drive index, codec, the fields it is read for); resolved once
        fields = {"tpdo1": ("statusword", "position_actual"), "tpdo2": (), "emcy": ("error_code",)}
        fields["hb"] = ("nmt_state",)
        self._dispatch: dict[int, tuple[str, int, FrameCodec, tuple[int, ...]]] = {}
        for i in range(4):
            for kind, name in (("tpdo1", "TPDO1"), ("tpdo2", "TPDO2"), ("emcy", "EMCY"), ("hb", "HEARTBEAT")):
                codec = m.frame(f"{name}_DRIVE{i + 1}")
                self._dispatch[codec.frame_id] = (kind, i, codec, codec.indices(*fields[kind]))
        # the COB-IDs of the four TPDO1 the cycle waits for each period (for the driver side)
        self.feedback_ids = frozenset(fid for fid, entry in self._dispatch.items() if entry[0] == "tpdo1")
        self._max_jump = self.settings.max_joint_speed * period / scaling.rad_per_increment
        self._limit = scaling.limit_permille
        self._nm_per_permille = scaling.nm_per_permille
        self.following = FollowingErrorMonitor(
            self.settings.following_error_window, self.settings.following_error_periods, period
        )

    # ------------------------------------------------------------------ operator actions
    def fault_reset(self) -> None:
        """Explicit recovery: fault-reset the drives and run the enable sequence again (the whole
        boot-up again if it had not finished)."""
        if self.status.mode in (Mode.QUICK_STOP, Mode.FAULT):
            self._fault_reset_pending = True
            self._hb_last = [None, None, None, None]
            self._enable_words = [Controlword.SHUTDOWN] * 4
            st = self.status
            st.stop, st.stop_reason = None, ""
            if self.boot is not None and not self.boot.done:
                self.boot = BootMaster(self.boot.config, self._messages)
                st.mode = Mode.INIT
                return
            st.mode = Mode.ENABLING
            st.enable_periods = 0
            st.missing = [0, 0, 0, 0]
            self.law.reset()

    def note_overrun(self) -> None:
        """The real-time runner reports a period whose deadline was missed."""
        self.status.overruns += 1

    def quick_stop(self, stop: Stop | str) -> None:
        """Stop all drives (quick stop, zero torque) and say why: mode FAULT for a drive fault,
        QUICK_STOP for the controller's own stop (StopCode.fault); a reason in words is a stop asked
        for from outside the cycle (StopCode.EXTERNAL).  The first stop stays."""
        if isinstance(stop, str):
            stop = Stop(StopCode.EXTERNAL, text=stop)
        st = self.status
        if st.mode not in (Mode.QUICK_STOP, Mode.FAULT):
            st.mode = Mode.FAULT if stop.code.fault else Mode.QUICK_STOP
            st.stop, st.stop_reason = stop, stop.reason

    # ------------------------------------------------------------------ period boundary
    def start_period(self) -> list[Frame]:
        """Frames to send at the period boundary: SYNC (and NMT start at boot, heartbeat)."""
        st = self.status
        out: list[Frame] = []
        if st.mode is _INIT:
            if self.boot is not None:
                out += self.boot.start_frames()
            else:
                out.append((self._nmt.frame_id, self._nmt_pack(NmtCommand.START, 0)))
                st.mode = Mode.ENABLING
        if st.periods % self.settings.heartbeat_periods == 0:
            out.append((self._heartbeat.frame_id, self._heartbeat_pack(NmtState.OPERATIONAL)))
        self._sync_counter = self._sync_counter % 240 + 1
        out.append((self._sync.frame_id, self._sync_pack(self._sync_counter)))
        return out

    # ------------------------------------------------------------------ after the feedback
    def finish_period(self, received: Iterable[Frame]) -> list[Frame]:
        """Decode this period's feedback, run the law, and return the frames to send."""
        st = self.status
        boot = self.boot if st.mode is _INIT else None
        fb = self.decode(received, boot)
        self.react(fb)
        if st.mode is _INIT and self.boot is not None:
            out = self._boot()
        elif st.mode is _ENABLING:
            out = self._enable(fb.statusword)
            if st.mode is _RUNNING:  # enabled this period: the first command goes out now
                out = self._run(fb.position)
        elif st.mode is _RUNNING:
            out = self._run(fb.position)
        else:
            out = self._stopped_frames()
        st.periods += 1
        return out

    def decode(self, received: Iterable[Frame], boot: BootMaster | None = None) -> Feedback:
        """The decode stage: this period's frames by COB-ID and DBC signal name.  The boot-up's SDO
        responses and the heartbeats go to ``boot`` (during the boot-up); unknown IDs (or the
        controller's own, sent by someone else) count as foreign, wrong lengths as rejected."""
        st = self.status
        fb = Feedback()
        for frame_id, data in received:
            if boot is not None and frame_id in self._boot_ids:
                boot.on_frame(frame_id, data)
                continue
            entry = self._dispatch.get(frame_id)
            if entry is None:  # unknown, or one of our own IDs sent by someone else
                st.foreign_frames += 1
                continue
            kind, i, codec, at = entry
            try:
                values = codec.decode_raw(data)
            except FrameError:
                st.rejected_frames += 1
                continue
            if kind == "tpdo1":
                fb.statusword[i], fb.position[i] = values[at[0]], values[at[1]]
            elif kind == "emcy":
                fb.events.append(("emcy", i, values[at[0]]))
            elif kind == "hb":
                fb.events.append(("heartbeat", i, values[at[0]]))
                if boot is not None:
                    boot.on_frame(frame_id, data)
        return fb

    def react(self, fb: Feedback) -> None:
        """The reactions to what the frames report: an EMCY with an error code and a heartbeat that
        left NMT operational stop the drives; the heartbeat consumer; the statuswords' states."""
        st = self.status
        for kind, i, value in fb.events:
            if kind == "emcy":
                if value != 0:
                    self.quick_stop(Stop(StopCode.EMCY, i + 1, (value,)))
            else:
                self._drive_heartbeat(i, value)
        if self._hb_timeout:
            self._check_heartbeats()
        for i, sw in enumerate(fb.statusword):
            if sw is not None:
                st.drive_states[i] = decode_statusword(sw)
                if sw & SW_INTERNAL_LIMIT:
                    st.torque_limited[i] += 1

    def _boot(self) -> list[Frame]:
        st = self.status
        boot = self.boot
        assert boot is not None
        out = boot.step()
        st.boot_periods += 1
        if boot.error:
            self.quick_stop(Stop(StopCode.BOOT, text=boot.error))
            return out + self._stopped_frames()
        if boot.done:
            st.mode = Mode.ENABLING
            st.enable_periods = 0
        if st.periods % self.settings.telemetry_divider == 0:
            out.append(self._status_frame())
        return out

    def _drive_heartbeat(self, i: int, state: int) -> None:
        """A heartbeat of drive i: (re-)arm its consumer; leaving NMT operational stops the run."""
        st = self.status
        self._hb_last[i] = st.periods
        if st.mode is _RUNNING and state != NmtState.OPERATIONAL:
            self.quick_stop(Stop(StopCode.LEFT_NMT, i + 1, (state,)))

    def _check_heartbeats(self) -> None:
        st = self.status
        for i, last in enumerate(self._hb_last):
            if last is not None and st.periods - last > self._hb_timeout:
                self._hb_last[i] = None  # re-armed by the next heartbeat
                stop = Stop(StopCode.HEARTBEAT_LOST, i + 1, (st.periods - last, self._hb_timeout))
                if st.mode is Mode.INIT and self.boot is not None:
                    self.boot.error = self.boot.error or f"boot-up: {stop.reason}"
                else:
                    self.quick_stop(stop)

    def _enable(self, statuswords: list[int | None]) -> list[Frame]:
        st = self.status
        st.enable_periods += 1
        # this period's states (react decoded them into drive_states); None: no TPDO1
        states = [st.drive_states[i] if sw is not None else None for i, sw in enumerate(statuswords)]
        words = []
        for i, state in enumerate(states):
            if state is PowerState.FAULT and self._fault_reset_pending:
                # bit 7 acts on its rising edge: pulse it (every other period) until the drive
                # leaves fault - its cause may outlast the first edge - or the enable timeout
                odd = st.enable_periods % 2
                words.append(Controlword.FAULT_RESET if odd else Controlword.DISABLE_VOLTAGE)
                continue
            if state is None and statuswords[i] is None:  # no TPDO1: hold the drive's last step
                words.append(self._enable_words[i])
                continue
            words.append(_ENABLE_STEP.get(state, Controlword.SHUTDOWN))  # type: ignore[arg-type]
        self._enable_words = words
        if all(s is PowerState.OPERATION_ENABLED for s in states):
            self._fault_reset_pending = False
            self._begin_cyclic()
        elif st.enable_periods >= self.settings.enable_timeout:
            known = [NO_STATE if s is None else int(s) for s in st.drive_states]
            return self._stop(Stop(StopCode.ENABLE_TIMEOUT, ints=(st.enable_periods,), states=tuple(known)))
        return [(fid, pack(w, 0)) for (fid, pack), w in zip(self._rpdo_pack, words, strict=True)]

    def _begin_cyclic(self) -> None:
        st = self.status
        st.mode = Mode.RUNNING
        st.k = 0
        st.missing = [0, 0, 0, 0]
        st.q_inc = None
        self._q_age = 1
        st.command = (0, 0, 0, 0)
        self._u_acted = (0.0, 0.0, 0.0, 0.0)
        self.law.reset()
        self.following.reset()

    # ------------------------------------------------------------------ the cyclic phase
    def _run(self, positions: list[int | None]) -> list[Frame]:
        """One period of the cyclic phase: checks, measure, estimate, control, encode."""
        st = self.status
        if None in positions:
            return self._hold(positions)
        st.missing = [0, 0, 0, 0]
        q_inc = tuple(positions)  # type: ignore[arg-type]
        stop = check_drive_states(st.drive_states)
        if stop is None and st.q_inc is not None:
            stop = check_encoder_jump(q_inc, st.q_inc, self._q_age, self._max_jump)
        if stop is not None:
            return self._stop(stop)
        fwd = self._measure(q_inc)
        x_meas = (fwd.x, fwd.y)
        lim = self.settings.workspace_half_width + self.settings.workspace_margin
        stop = check_forward_residual(fwd, self.settings.max_forward_residual) or check_workspace(fwd, lim)
        if stop is not None:
            return self._stop(stop)
        try:
            pose = self.mechanism.inverse(*x_meas, angles=self._pose_angles)
        except WorkspaceError as exc:
            return self._stop(Stop.from_workspace(StopCode.SINGULAR, exc))
        try:
            x_est = self._state_estimate(x_meas)
        except WorkspaceError as exc:  # the model's prediction from the last estimate
            return self._stop(Stop.from_workspace(StopCode.PREDICTION, exc))
        u_prev = tuple([c * self._nm_per_permille for c in st.command])  # u_{k-1}: acting during this one
        try:
            inp = LawInput(st.k, q_inc, x_meas, pose, x_est, u_prev, self.estimator.accel_bias)
            output = self.law.step(inp, self.reference)
        except WorkspaceError as exc:
            return self._stop(Stop.from_workspace(StopCode.REFERENCE, exc))
        stop = self.following.check(output.x_des, x_meas)
        if stop is not None:
            return self._stop(stop)
        command = self._quantise(output.torque)
        st.q_inc = q_inc
        self._q_age = 1
        st.x_meas = x_meas
        st.x_est = x_est
        st.forward_residual = fwd.residual_norm
        st.last_output = output
        self._u_acted = u_prev
        st.command = command
        out = self._rpdo_frames(_CW_ENABLE_OPERATION, command)
        # on the period (SYNC) count, as the status frame when stopped and the rig's telemetry: the
        # tracking frame and the rig's true position then describe the same SYNC (a monitor pairs them)
        if st.periods % self.settings.telemetry_divider == 0:
            out.extend(self._telemetry_frames(output))
        st.k += 1
        return out

    def _hold(self, positions: list[int | None]) -> list[Frame]:
        """A period with a TPDO1 missing: nothing is computed from stale or missing data - the last
        command goes out again and the estimate (if the law uses one) follows the model over the
        period with the torque that acted - until a drive has missed more than `max_missing`."""
        st = self.status
        st.missing_total += 1
        for i, p in enumerate(positions):
            st.missing[i] = 0 if p is not None else st.missing[i] + 1
        worst = max(range(4), key=lambda i: st.missing[i])
        if st.missing[worst] > self.settings.max_missing:
            return self._stop(Stop(StopCode.TPDO1_MISSING, worst + 1, (st.missing[worst],)))
        if st.q_inc is not None:
            self._q_age += 1
        if st.q_inc is not None and self._estimate:
            try:
                st.x_est = self.estimator.propagate(self._u_acted)
            except WorkspaceError as exc:
                return self._stop(Stop.from_workspace(StopCode.PREDICTION, exc))
        self._u_acted = tuple(c * self._nm_per_permille for c in st.command)
        st.k += 1
        return self._rpdo_frames(_CW_ENABLE_OPERATION, st.command)

    def _measure(self, q_inc: tuple[int, ...]) -> ForwardResult:
        """The measure stage: the tool point from the four counts by the nominal forward
        kinematics (each count read at the middle of its increment), started at the last one."""
        st = self.status
        guess = st.x_meas if st.q_inc is not None else (0.0, 0.0)
        angle = self.scaling.arm_angle
        return self.mechanism.forward([angle(q) for q in q_inc], guess)

    def _state_estimate(self, x_meas: tuple[float, float]) -> tuple[float, float, float, float]:
        """The estimate stage: the model-based estimate for a law that uses one, else the
        measurement and its backward difference; at the first measurement the tool at rest there."""
        st = self.status
        if st.q_inc is None:
            self.estimator.reset(x_meas)
            return (x_meas[0], x_meas[1], 0.0, 0.0)
        if self._estimate:
            return self.estimator.update(x_meas, self._u_acted)
        dt = self._q_age * self.period
        return (x_meas[0], x_meas[1], (x_meas[0] - st.x_meas[0]) / dt, (x_meas[1] - st.x_meas[1]) / dt)

    def _quantise(self, torque: tuple[float, ...]) -> tuple[int, ...]:
        """The law's N·m to the wire's per-mille: nearest (ties to even), limited to the drive's limit."""
        lim, nm = self._limit, self._nm_per_permille
        return tuple([max(-lim, min(lim, round(t / nm))) for t in torque])

    def _stop(self, stop: Stop) -> list[Frame]:
        self.quick_stop(stop)
        return self._stopped_frames()

    # ------------------------------------------------------------------ encode
    def _rpdo_frames(self, controlword: int, command: tuple[int, ...]) -> list[Frame]:
        return [(fid, pack(controlword, t)) for (fid, pack), t in zip(self._rpdo_pack, command, strict=True)]

    def _stopped_frames(self) -> list[Frame]:
        st = self.status
        st.command = (0, 0, 0, 0)
        self._u_acted = (0.0, 0.0, 0.0, 0.0)
        out = self._rpdo_frames(Controlword.QUICK_STOP, st.command)
        if st.periods % self.settings.telemetry_divider == 0:
            out.append(self._status_frame())
        return out

    def _status_frame(self) -> Frame:
        st = self.status
        out = st.last_output
        return self._telemetry[2].frame(
            {
                "state": int(st.mode),
                "law": self.law_id,
                "overruns": st.overruns,
                "s_unproductive": out.s_unproductive if out else 0.0,
                "cycle": st.periods % 65536,
            },
        )

    def _telemetry_frames(self, output: LawOutput) -> list[Frame]:
        sch, trk, _ = self._telemetry
        st = self.status
        s = output.s_channel
        return [
            sch.frame({"s_channel_1": s[0], "s_channel_2": s[1], "s_channel_3": s[2], "s_channel_4": s[3]}),
            trk.frame(
                {
                    "x_des": output.x_des[0],
                    "y_des": output.x_des[1],
                    "err_x": output.x_des[0] - st.x_meas[0],
                    "err_y": output.x_des[1] - st.x_meas[1],
                },
            ),
            self._status_frame(),
        ]


# ---------------------------------------------------------------------- the checks
def check_drive_states(states: list[PowerState | None]) -> Stop | None:
    """Every drive must be in "operation enabled" while the law runs (a drive fault, a quick stop
    or a corrupted statusword otherwise)."""
    for i, ds in enumerate(states):
        if ds is not _OPERATION_ENABLED:
            return Stop(StopCode.LEFT_ENABLED, i + 1, (NO_STATE if ds is None else int(ds),))
    return None


def check_encoder_jump(
    q_inc: tuple[int, ...], q_last: tuple[int, ...], age: int, max_jump: float
) -> Stop | None:
    """No count may move further than the mechanism can in the ``age`` periods since the last valid
    one (``max_jump`` increments per period: max_joint_speed·Ts)."""
    limit = max_jump * age
    for i in range(4):
        delta = q_inc[i] - q_last[i]
        if abs(delta) > limit:
            return Stop(StopCode.ENCODER_JUMP, i + 1, (delta, age), (limit,))
    return None


def check_forward_residual(fwd: ForwardResult, limit: float) -> Stop | None:
    """Four counts that no tool point explains (the forward kinematics' residual beyond ``limit``,
    m; 0 = off): a stuck or slipping encoder.  A NaN residual fails too."""
    residual = fwd.residual_norm
    if limit and not residual <= limit:
        worst = max(range(4), key=lambda i: abs(fwd.residual[i]))
        return Stop(StopCode.FORWARD_RESIDUAL, worst + 1, reals=(residual, limit))
    return None


def check_workspace(fwd: ForwardResult, limit: float) -> Stop | None:
    """The measured tool point must be finite and within |x|, |y| <= ``limit`` (m)."""
    x, y = fwd.x, fwd.y
    if not (math.isfinite(x) and math.isfinite(y)) or abs(x) > limit or abs(y) > limit:
        return Stop(StopCode.WORKSPACE, reals=(x, y))
    return None


class _TelemetryEncoder:
    """One telemetry frame from physical values by signal name: informative, so a value beyond its
    signal's range is sent saturated, not refused (codec.Saturator: one rule for NaN and inf)."""

    def __init__(self, codec: FrameCodec) -> None:
        self.codec = codec
        self._signals = tuple((s.name, s.saturator().raw) for s in codec.signals)

    def frame(self, values: dict[str, float]) -> Frame:
        return self.codec.frame_id, self.codec.encode_raw(*[raw(values[name]) for name, raw in self._signals])
