"""The monitor's state, built from decoded CAN frames alone (DESIGN.md §1, §4).

:class:`MonitorModel` is fed every frame seen on the bus -- ``feed(timestamp, frame_id, data)`` -- and
keeps what the dashboard shows: per-drive commands and CiA 402 states, the controller's S-channels and
tracking error, the rig's truth (simulation only), emergencies, heartbeats, frame counters and the bus
load.  Because it needs nothing but the frames, the same code monitors the simulated rig and real
hardware.  ``snapshot()`` returns a small, picklable, frozen :class:`MonitorSnapshot` of plain numbers,
which is what crosses the pipe to the dashboard's render process.

``feed`` runs in the control loop's process, so it is kept cheap: every arbitration ID is resolved to
a decoder and a handler at construction, frames are decoded with the codec's raw ``struct`` path and
scaled with the DBC factors fetched once, and everything derived (rates, windows, the per-drive split)
is left to ``snapshot()``.

What is computed, and from what:

- commanded torque at the arm = RPDO1 ``target_torque`` (‰ of rated motor torque) × rated torque ×
  gear (0.02 N·m per ‰ for the reference robot); limit = motor limit × gear (40 N·m).
- frames/s and observed bus load: frames whose timestamps lie in the last second before "now", with
  worst-case stuffed frame sizes (``47 + 8s + floor((34 + 8s - 1)/4)`` bits, ``67 + ...`` for extended
  IDs) over the configured bitrate.  "Now" is ``snapshot(wall_time=...)`` if given, else the newest
  fed timestamp (so a silent bus keeps its last rate unless the caller passes the wall clock).
- real-time factor = Δ``sim_time`` / Δtimestamp between RIG_INTERNAL frames over the last second of
  timestamps (and since the first one): the runner feeds wall-clock timestamps.
- controller tracking error = CTRL_TRACKING ``err_x, err_y`` (desired − the controller's estimate);
  the controller's estimate = desired − that error.  True tracking error = desired − RIG_POSITION
  true point *of the same SYNC period* (each frame belongs to the period of the last SYNC before
  it; the firmware and the rig send their telemetry on the same SYNC count): the quantity the
  recording and the run summary have, |x_des(t_k) − x_true(t_k)|, sampled at the telemetry periods
  and exact to the wire's 10 µm x_des LSB; max and RMS of its norm over those samples.  CTRL_TRACKING
  comes only from periods in which the law ran, so after a stop no new sample is formed, and while
  CTRL_STATUS reports the controller not running there is no "now" error (no desired point).
- per-drive productive/unproductive split of the S-channels: the telemetry carries only the four
  S values and the norm of their unproductive part.  The split is eq. (11) recomputed here: A = R1ᵀ
  of the *nominal* mechanism (what the controller knows) at the controller's estimated tool point,
  productive = R1(R1ᵀR1)⁻¹R1ᵀ·I, unproductive = I − productive.  Its norm is reported next to the
  controller's own (``s_unproductive_split_norm`` vs ``s_unproductive``) as a cross-check; they differ
  by the wire quantisation (2 mN·m S LSB, 10 µm x_des LSB) only.  Disable with ``split=False``.
- missing TPDO1: SYNC periods after which not all four TPDO1 arrived before the next SYNC.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_model.cia402 import decode_statusword
from firmware_model.codec import FrameCodec, FrameError, MessageSet
from firmware_model.mechanism import Mechanism, WorkspaceError
from firmware_model.projection import project
from firmware_model.sdo import SDO_REQUEST_BASE, SDO_RESPONSE_BASE
from firmware_model.units import DriveScaling

from ..wire.busload import frame_bits_worst_case

__all__ = [
    "EXTENDED_FLAG",
    "N_DRIVES",
    "DriveSnapshot",
    "MonitorModel",
    "MonitorSnapshot",
    "Trend",
    "frame_bits_worst_case",
]

N_DRIVES = 4
EXTENDED_FLAG = 0x8000_0000
"""OR this into ``frame_id`` for a 29-bit frame (as SocketCAN's CAN_EFF_FLAG) so it is not taken for
the 11-bit frame of the same number."""

_WINDOW_S = 1.0  # frames/s, bus load and real-time factor are measured over this much time
_WINDOW_MAXLEN = 1 << 15  # > 1 s of the densest classic bus (~18 000 frames/s at 1 Mbit/s)
_UNKNOWN_IDS_KEPT = 16


@dataclass(frozen=True)
class DriveSnapshot:
    """One drive as the frames report it; None where no frame has said yet."""

    drive: int  # 1..4 (CANopen node id)
    torque_permille: int | None  # RPDO1 target torque, ‰ of rated motor torque
    torque_nm: float | None  # the same at the arm (N·m)
    torque_limited: bool  # |command| at or beyond the drive's limit
    controlword: int | None
    statusword: int | None
    state: str | None  # PowerState name, "UNDEFINED" for a pattern CiA 402 does not define
    position_inc: int | None  # TPDO1 position actual (motor encoder increments)
    angle_rad: float | None  # the same at the arm (rad)
    s_channel: float | None  # CTRL_SCHANNEL, N·m arm side
    s_productive: float | None  # computed split (see module doc), N·m
    s_unproductive: float | None
    s_trend: tuple[float, ...]  # S-channel over the last trend_seconds (downsampled), N·m
    emcy_code: int | None  # last EMCY error code (0 = error reset)
    emcy_name: str | None  # its name in the DBC value table, or hex
    emcy_register: int | None
    nmt_state: str | None  # from the drive's heartbeat


@dataclass(frozen=True)
class MonitorSnapshot:
    """Everything the dashboard shows, as plain numbers and strings (small, picklable)."""

    wall_time: float | None  # the "now" the rates refer to (s, timestamp clock)
    # counters
    frames_total: int
    frames_per_s: float
    unknown_frames: int
    unknown_ids: tuple[int, ...]  # the first distinct unknown IDs seen (EXTENDED_FLAG set for 29-bit)
    bad_frames: int  # known ID, payload does not fit the DBC (wrong DLC)
    syncs: int
    missing_tpdo1: int  # SYNC periods without all four TPDO1 before the next SYNC
    bitrate: int
    bus_load_observed: float | None  # fraction of the bitrate, worst-case stuffing, last second
    bus_load_configured: float | None  # precomputed worst case (busload) handed to the model
    # drives
    drives: tuple[DriveSnapshot, ...]
    torque_limit_nm: float  # arm side
    # controller
    controller_state: str | None
    law: str | None
    overruns: int | None  # late control periods
    cycle: int | None
    s_unproductive: float | None  # the controller's unproductive S-channel norm (N·m)
    s_unproductive_trend: tuple[float, ...]
    s_unproductive_split_norm: float | None  # norm of the split computed here (cross-check)
    # tool point (m) and tracking errors (µm)
    x_des: float | None
    y_des: float | None
    x_est: float | None  # the controller's estimate: desired − its tracking error
    y_est: float | None
    x_true: float | None  # rig, simulation only
    y_true: float | None
    err_ctrl_x_um: float | None
    err_ctrl_y_um: float | None
    err_ctrl_um: float | None  # norm, now
    err_ctrl_max_um: float | None
    err_ctrl_rms_um: float | None
    err_ctrl_trend_um: tuple[float, ...]
    err_true_x_um: float | None
    err_true_y_um: float | None
    err_true_um: float | None
    err_true_max_um: float | None
    err_true_rms_um: float | None
    err_true_samples: int
    err_true_trend_um: tuple[float, ...]
    # rig (simulation only)
    internal_torque: float | None  # N·m arm side
    internal_torque_trend: tuple[float, ...]
    rig_flags: int | None
    sim_time: float | None  # s
    real_time_factor: float | None  # Δsim / Δwall over the last second
    real_time_factor_mean: float | None  # since the first RIG_INTERNAL
    nmt: tuple[tuple[str, str], ...]  # (node, NMT state) for every heartbeat seen
    trend_seconds: float
    trend_period: float  # s between raw trend samples (the telemetry period)
    s_channels: bool = True  # the law has S-channels (False: GPC, a user law without: shown n/a)
    run_status: str | None = None  # how the run ended (the live dashboard's final frame), else None
    keys: str | None = None  # key hints to show ("q quit"), where the viewer takes keys


class _ErrStats:
    """Now / max / RMS of an error norm over the run, and its trend."""

    __slots__ = ("count", "ex", "ey", "max", "norm", "sumsq", "trend")

    def __init__(self, maxlen: int, points: int) -> None:
        self.trend = Trend(maxlen, points)
        self.count = 0
        self.sumsq = 0.0
        self.max = 0.0
        self.ex = self.ey = self.norm = math.nan

    def add(self, ex_um: float, ey_um: float) -> None:
        norm = math.hypot(ex_um, ey_um)
        self.ex, self.ey, self.norm = ex_um, ey_um, norm
        self.count += 1
        self.sumsq += norm * norm
        if norm > self.max:
            self.max = norm
        self.trend.append(norm)

    def rms(self) -> float | None:
        return math.sqrt(self.sumsq / self.count) if self.count else None


def _opt(value: float) -> float | None:
    return None if value != value else value  # NaN marks "not received"


class Trend:
    """The last ``maxlen`` samples of one value (a ring buffer at the telemetry rate), plus block means.

    The block means (``points`` of them over the same span) are updated as samples arrive, so a
    snapshot copies a short tuple instead of averaging the whole buffer.
    """

    __slots__ = ("_acc", "_k", "block", "means", "samples")

    def __init__(self, maxlen: int, points: int) -> None:
        self.samples: deque[float] = deque(maxlen=maxlen)
        self.block = max(1, -(-maxlen // max(1, points)))  # samples per mean
        self.means: deque[float] = deque(maxlen=max(1, maxlen // self.block))
        self._acc = 0.0
        self._k = 0

    def append(self, value: float) -> None:
        """Add one sample."""
        self.samples.append(value)
        self._acc += value
        self._k += 1
        if self._k == self.block:
            self.means.append(self._acc / self.block)
            self._acc, self._k = 0.0, 0

    def points(self) -> tuple[float, ...]:
        """The block means, oldest first, with the mean of the block in progress last."""
        if self._k:
            return (*self.means, self._acc / self._k)
        return tuple(self.means)


class MonitorModel:
    """Monitor state fed with raw CAN frames; see the module doc for what is computed and how."""

    def __init__(
        self,
        message_set: MessageSet,
        period: float = 0.002,
        trend_seconds: float = 10.0,
        *,
        trend_points: int = 48,
        scaling: DriveScaling | None = None,
        mechanism: Mechanism | None = None,
        split: bool = True,
        bus_load: float | None = None,
        bitrate: int = 1_000_000,
        telemetry_divider: int | None = None,
        law_name: str | None = None,
        s_channels: bool | None = None,
    ) -> None:
        """Resolve every frame of ``message_set`` once.

        ``period``: control period Ts (s). ``scaling`` / ``mechanism``: drive constants and the nominal
        mechanism for the per-drive S split; both default to the packaged reference robot.
        ``bus_load``: precomputed worst-case load fraction to show. ``telemetry_divider``: telemetry
        every n-th period (default: the DBC's CTRL_SCHANNEL / SYNC cycle-time ratio), sets the trend length.
        ``trend_points``: how many block means of each trend a snapshot carries.
        ``law_name``: what to show for a law CTRL_STATUS calls "other" (a user's own law, by its name).
        ``s_channels``: whether the law has S-channels (None: all but GPC have, by CTRL_STATUS.law).
        """
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        if not trend_seconds > 0:
            raise ValueError(f"trend_seconds must be > 0 s, got {trend_seconds}")
        if not bitrate > 0:
            raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate}")
        if scaling is None or (split and mechanism is None):
            from redpar_hil.config import load_robot  # only when a default is needed

            robot = load_robot()
            scaling = scaling or robot.drive
            if split and mechanism is None:
                mechanism = robot.nominal_mechanism()
        self.message_set = message_set
        self.law_name = law_name
        self.s_channels = s_channels
        self.period = period
        self.trend_seconds = trend_seconds
        self.scaling = scaling
        self.mechanism = mechanism if split else None
        self.bus_load_configured = bus_load
        self.bitrate = bitrate
        if telemetry_divider is None:
            telemetry_divider = self._dbc_telemetry_divider(message_set)
        if telemetry_divider < 1:
            raise ValueError(f"telemetry_divider must be >= 1, got {telemetry_divider}")
        self.telemetry_divider = telemetry_divider
        self.trend_period = period * telemetry_divider
        self._trend_len = max(2, math.ceil(trend_seconds / self.trend_period))
        if trend_points < 1:
            raise ValueError(f"trend_points must be >= 1, got {trend_points}")
        self._trend_points = trend_points
        self._nm_per_permille = scaling.nm_per_permille
        self._limit_permille = scaling.limit_permille
        self._rad_per_inc = scaling.rad_per_increment
        self._bits = tuple(frame_bits_worst_case(n) for n in range(65))
        self._bits_ext = tuple(frame_bits_worst_case(n, True) for n in range(65))
        self._reset_state()
        self._dispatch: dict[int, tuple[Callable[[Any], tuple[int, ...]], Callable[[float, Any], None]]] = {}
        self._build_dispatch()

    # ---------------------------------------------------------------- construction
    @staticmethod
    def _dbc_telemetry_divider(message_set: MessageSet) -> int:
        try:
            base = message_set.frame("SYNC").cycle_time
            tele = message_set.frame("CTRL_SCHANNEL").cycle_time
        except FrameError:
            return 20
        if not base or not tele:
            return 20
        return max(1, round(tele / base))

    def _reset_state(self) -> None:
        nan, n, p = math.nan, self._trend_len, self._trend_points
        self._frames = 0
        self._unknown = 0
        self._unknown_ids: dict[int, None] = {}
        self._bad = 0
        self._syncs = 0
        self._missing = 0
        self._tpdo_mask = 0  # the drives whose TPDO1 came since the last SYNC
        self._operational = 0  # the drives known to be NMT operational (heartbeat, or a PDO seen)
        self._owed = 0  # the drives operational at the last SYNC: each owes it a TPDO1
        self._last_ts: float | None = None
        self._first_ts: float | None = None
        self._window: deque[tuple[float, int]] = deque(maxlen=_WINDOW_MAXLEN)
        self._window_bits = 0
        # drives
        self._torque: list[int | None] = [None] * N_DRIVES
        self._cw: list[int | None] = [None] * N_DRIVES
        self._sw: list[int | None] = [None] * N_DRIVES
        self._pos: list[int | None] = [None] * N_DRIVES
        self._emcy: list[tuple[int, int, str] | None] = [None] * N_DRIVES
        self._nmt: dict[str, str] = {}
        # controller telemetry
        self._ich = [nan] * N_DRIVES
        self._ich_trend = [Trend(n, p) for _ in range(N_DRIVES)]
        self._status: tuple[int, ...] | None = None
        self._unprod = nan
        self._unprod_trend = Trend(n, p)
        self._des = (nan, nan)
        self._err = (nan, nan)  # m
        self._ctrl = _ErrStats(n, p)
        self._true_pt = (nan, nan)
        self._true = _ErrStats(n, p)
        self._des_sync = self._true_sync = -1  # SYNC count of the newest desired / true point
        self._paired_sync = -1  # SYNC count of the newest (desired, true) pair
        self._running: bool | None = None  # CTRL_STATUS: the controller runs its law
        # rig telemetry
        self._internal = nan
        self._internal_trend = Trend(n, p)
        self._rig_flags: int | None = None
        self._sim_time = nan
        self._rtf_window: deque[tuple[float, float]] = deque(
            maxlen=max(4, 4 * math.ceil(1 / self.trend_period))
        )
        self._rtf_first: tuple[float, float] | None = None
        self._split_cache: tuple[tuple[float, ...], tuple[float, ...] | None] | None = None

    def reset(self) -> None:
        """Forget everything received (counters, states, statistics, trends)."""
        self._reset_state()
        self._dispatch.clear()  # the handlers hold the state containers they update
        self._build_dispatch()

    def _frame(self, name: str) -> FrameCodec | None:
        return self.message_set.frame(name) if name in self.message_set else None

    def _add(self, codec: FrameCodec | None, handler: Callable[[float, Any], None]) -> None:
        if codec is None:
            return
        key = codec.frame_id | (EXTENDED_FLAG if codec.is_extended_frame else 0)
        self._dispatch[key] = (codec.decode_raw, handler)

    @staticmethod
    def _idx(codec: FrameCodec, signal: str) -> int:
        codec.signal(signal)  # FrameError naming the valid signals if the DBC lacks it
        return codec.signal_names.index(signal)

    def _build_dispatch(self) -> None:
        for i in range(N_DRIVES):
            node = i + 1
            if (c := self._frame(f"RPDO1_DRIVE{node}")) is not None:
                self._add(
                    c, self._rpdo1_handler(i, self._idx(c, "controlword"), self._idx(c, "target_torque"))
                )
            if (c := self._frame(f"TPDO1_DRIVE{node}")) is not None:
                self._add(
                    c, self._tpdo1_handler(i, self._idx(c, "statusword"), self._idx(c, "position_actual"))
                )
            if (c := self._frame(f"EMCY_DRIVE{node}")) is not None:
                self._add(c, self._emcy_handler(i, c))
        for codec in self.message_set.frames:
            if codec.name.startswith("HEARTBEAT_"):
                self._add(codec, self._heartbeat_handler(codec))
        self._add(self._frame("SYNC"), self._on_sync)
        self._add(self._frame("CTRL_SCHANNEL"), self._schannel_handler())
        self._add(self._frame("CTRL_STATUS"), self._status_handler())
        self._add(self._frame("CTRL_TRACKING"), self._tracking_handler())
        self._add(self._frame("RIG_POSITION"), self._rig_position_handler())
        self._add(self._frame("RIG_INTERNAL"), self._rig_internal_handler())
        # the drives' SDO channels (CiA 301 predefined IDs, not in the DBC: the controller's boot-up)
        for node in range(1, N_DRIVES + 1):
            for base in (SDO_REQUEST_BASE, SDO_RESPONSE_BASE):
                self._dispatch[base + node] = (bytes, self._ignore)
        # frames with nothing to show (NMT, TPDO2) are known: decoded for the DLC check, then ignored
        for codec in self.message_set.frames:
            key = codec.frame_id | (EXTENDED_FLAG if codec.is_extended_frame else 0)
            self._dispatch.setdefault(key, (codec.decode_raw, self._ignore))

    # ---------------------------------------------------------------- handlers (hot path)
    @staticmethod
    def _ignore(timestamp: float, raw: tuple[int, ...]) -> None:
        pass

    def _on_sync(self, timestamp: float, raw: tuple[int, ...]) -> None:
        # CiA 301: only an operational node sends PDOs, so a SYNC is owed a TPDO1 by each drive that
        # was operational when it came - not by the controller's or the rig's node, and not during
        # the boot-up (drives pre-operational) nor in the period a drive was started in
        owed = self._owed
        if owed and self._tpdo_mask & owed != owed:
            self._missing += 1
        self._syncs += 1
        self._tpdo_mask = 0
        self._owed = self._operational

    def _rpdo1_handler(self, i: int, cw: int, tq: int) -> Callable[[float, tuple[int, ...]], None]:
        cws, torques = self._cw, self._torque

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            cws[i] = raw[cw]
            torques[i] = raw[tq]

        return handler

    def _tpdo1_handler(self, i: int, sw: int, pos: int) -> Callable[[float, tuple[int, ...]], None]:
        sws, positions, bit = self._sw, self._pos, 1 << i
        nmt, node = self._nmt, f"DRIVE{i + 1}"

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            sws[i] = raw[sw]
            positions[i] = raw[pos]
            self._tpdo_mask |= bit
            if nmt.get(node) != "operational":  # a PDO proves it: nodes send PDOs in operational only
                nmt[node] = "operational"  # (the next heartbeat says so up to a second later)
                self._operational |= bit

        return handler

    def _emcy_handler(self, i: int, codec: FrameCodec) -> Callable[[float, tuple[int, ...]], None]:
        ic, ir = self._idx(codec, "error_code"), self._idx(codec, "error_register")
        names = codec.signal("error_code").choices
        emcy = self._emcy

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            code = raw[ic]
            emcy[i] = (code, raw[ir], names.get(code, f"0x{code:04X}"))

        return handler

    def _heartbeat_handler(self, codec: FrameCodec) -> Callable[[float, tuple[int, ...]], None]:
        node = codec.name.removeprefix("HEARTBEAT_")
        idx = self._idx(codec, "nmt_state")
        names = codec.signal("nmt_state").choices
        nmt = self._nmt
        drive = [i for i in range(N_DRIVES) if node == f"DRIVE{i + 1}"]
        bit = 1 << drive[0] if drive else 0

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            v = raw[idx]
            state = nmt[node] = names.get(v, f"0x{v:02X}")
            if state == "operational":
                self._operational |= bit
            else:
                self._operational &= ~bit

        return handler

    def _schannel_handler(self) -> Callable[[float, tuple[int, ...]], None]:
        c = self._frame("CTRL_SCHANNEL")
        assert c is not None
        cols = tuple(self._idx(c, f"s_channel_{k + 1}") for k in range(N_DRIVES))
        scales = tuple(c.signals[j].scale for j in cols)
        offsets = tuple(c.signals[j].offset for j in cols)
        ich, trends = self._ich, self._ich_trend

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            for k in range(N_DRIVES):
                v = raw[cols[k]] * scales[k] + offsets[k]
                ich[k] = v
                trends[k].append(v)

        return handler

    def _status_handler(self) -> Callable[[float, tuple[int, ...]], None]:
        c = self._frame("CTRL_STATUS")
        assert c is not None
        iu = self._idx(c, "s_unproductive")
        s = c.signals[iu]
        scale, offset = s.scale, s.offset

        running = self._idx(c, "state")
        running_raw = next((raw for raw, name in c.signal("state").choices.items() if name == "running"), 2)

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            self._status = raw
            self._running = raw[running] == running_raw
            v = raw[iu] * scale + offset
            self._unprod = v
            self._unprod_trend.append(v)

        return handler

    def _tracking_handler(self) -> Callable[[float, tuple[int, ...]], None]:
        c = self._frame("CTRL_TRACKING")
        assert c is not None
        cols = [self._idx(c, n) for n in ("x_des", "y_des", "err_x", "err_y")]
        (sxd, oxd), (syd, oyd), (sex, oex), (sey, oey) = (
            (c.signals[j].scale, c.signals[j].offset) for j in cols
        )
        jxd, jyd, jex, jey = cols

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            self._des = (raw[jxd] * sxd + oxd, raw[jyd] * syd + oyd)
            ex, ey = raw[jex] * sex + oex, raw[jey] * sey + oey
            self._err = (ex, ey)
            self._ctrl.add(ex * 1e6, ey * 1e6)
            self._des_sync = self._syncs
            if self._true_sync == self._syncs:
                self._pair()

        return handler

    def _rig_position_handler(self) -> Callable[[float, tuple[int, ...]], None]:
        c = self._frame("RIG_POSITION")
        assert c is not None
        jx, jy = self._idx(c, "x_true"), self._idx(c, "y_true")
        sx, ox, sy, oy = c.signals[jx].scale, c.signals[jx].offset, c.signals[jy].scale, c.signals[jy].offset

        nmt = self._nmt

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            self._true_pt = (raw[jx] * sx + ox, raw[jy] * sy + oy)
            self._true_sync = self._syncs
            if nmt.get("RIG") != "operational":  # the rig's telemetry node sends in operational only
                nmt["RIG"] = "operational"
            if self._des_sync == self._syncs:
                self._pair()

        return handler

    def _pair(self) -> None:
        """One true-error sample from the desired and the true point of this SYNC period (once)."""
        if self._paired_sync == self._syncs:
            return
        self._paired_sync = self._syncs
        (xd, yd), (xt, yt) = self._des, self._true_pt
        self._true.add((xd - xt) * 1e6, (yd - yt) * 1e6)

    def _rig_internal_handler(self) -> Callable[[float, tuple[int, ...]], None]:
        c = self._frame("RIG_INTERNAL")
        assert c is not None
        ji, jt = self._idx(c, "internal_torque"), self._idx(c, "sim_time")
        jf = self._idx(c, "rig_flags") if "rig_flags" in c.signal_names else None
        si, oi, st, ot = c.signals[ji].scale, c.signals[ji].offset, c.signals[jt].scale, c.signals[jt].offset

        def handler(timestamp: float, raw: tuple[int, ...]) -> None:
            v = raw[ji] * si + oi
            self._internal = v
            self._internal_trend.append(v)
            sim = raw[jt] * st + ot
            if sim < self._sim_time:  # a new run: the real-time factor starts over
                self._rtf_window.clear()
                self._rtf_first = None
            self._sim_time = sim
            self._rtf_window.append((timestamp, sim))
            if self._rtf_first is None:
                self._rtf_first = (timestamp, sim)
            if jf is not None:
                self._rig_flags = raw[jf]

        return handler

    # ---------------------------------------------------------------- public
    def feed(self, timestamp: float, frame_id: int, data: bytes | bytearray | memoryview) -> None:
        """Take one frame seen on the bus at ``timestamp`` (s); 29-bit IDs carry :data:`EXTENDED_FLAG`."""
        n = len(data)
        if self._first_ts is None:
            self._first_ts = timestamp
        self._frames += 1
        self._last_ts = timestamp
        try:
            bits = (self._bits_ext if frame_id & EXTENDED_FLAG else self._bits)[n]
        except IndexError:
            bits = frame_bits_worst_case(n, bool(frame_id & EXTENDED_FLAG))
        window = self._window
        if len(window) == _WINDOW_MAXLEN:  # full: the oldest entry drops out of the running sum
            self._window_bits -= window[0][1]
        window.append((timestamp, bits))
        self._window_bits += bits
        entry = self._dispatch.get(frame_id)
        if entry is None:
            self._unknown += 1
            if len(self._unknown_ids) < _UNKNOWN_IDS_KEPT:
                self._unknown_ids[frame_id] = None
            return
        try:
            raw = entry[0](data)
        except FrameError:
            self._bad += 1
            return
        entry[1](timestamp, raw)

    def count_bad(self, timestamp: float | None = None) -> None:
        """Count a frame that arrived unusable without a payload to decode (e.g. a CAN error frame)."""
        self._frames += 1
        self._bad += 1
        if timestamp is not None:
            self._last_ts = timestamp

    def trends(self) -> dict[str, deque[float]]:
        """The raw trend ring buffers (telemetry rate, the last ``trend_seconds``), by name."""
        out = {f"s_channel_{k + 1}": t.samples for k, t in enumerate(self._ich_trend)}
        out["s_unproductive"] = self._unprod_trend.samples
        out["internal_torque"] = self._internal_trend.samples
        out["err_ctrl_um"] = self._ctrl.trend.samples
        out["err_true_um"] = self._true.trend.samples
        return out

    @property
    def frames_total(self) -> int:
        """Frames fed so far."""
        return self._frames

    @property
    def last_timestamp(self) -> float | None:
        """Timestamp of the newest frame fed, or None."""
        return self._last_ts

    def _rates(self, now: float) -> tuple[float, float | None]:
        """(frames/s, observed load) over the last second before ``now``."""
        window = self._window
        if not window:
            return 0.0, None
        cutoff = now - _WINDOW_S
        while window and window[0][0] <= cutoff:
            self._window_bits -= window.popleft()[1]
        if not window:
            return 0.0, 0.0
        assert self._first_ts is not None
        span = min(_WINDOW_S, now - self._first_ts)  # a young run: the time since its first frame
        if span <= 0:
            return 0.0, None
        return len(window) / span, self._window_bits / span / self.bitrate

    def _rtf(self) -> tuple[float | None, float | None]:
        w = self._rtf_window
        if len(w) < 2:
            return None, None
        t_new, s_new = w[-1]
        while len(w) > 2 and w[1][0] <= t_new - _WINDOW_S:
            w.popleft()
        t_old, s_old = w[0]
        now_rtf = (s_new - s_old) / (t_new - t_old) if t_new > t_old else None
        mean = None
        if self._rtf_first is not None and t_new > self._rtf_first[0]:
            mean = (s_new - self._rtf_first[1]) / (t_new - self._rtf_first[0])
        return now_rtf, mean

    def _split(self) -> tuple[float, ...] | None:
        """Per-drive unproductive part of the S-channels, recomputed (see module doc); cached."""
        if self.mechanism is None or any(v != v for v in self._ich) or self._err[0] != self._err[0]:
            return None
        key = (*self._ich, *self._des, *self._err)
        if self._split_cache is not None and self._split_cache[0] == key:
            return self._split_cache[1]
        x, y = self._des[0] - self._err[0], self._des[1] - self._err[1]
        try:
            r1 = self.mechanism.r1(self.mechanism.inverse(x, y))
            productive = project(r1, self._ich)
            result: tuple[float, ...] | None = tuple(
                v - p for v, p in zip(self._ich, productive, strict=True)
            )
        except (WorkspaceError, ZeroDivisionError):
            result = None
        self._split_cache = (key, result)
        return result

    def snapshot(self, wall_time: float | None = None) -> MonitorSnapshot:
        """The current state; rates refer to ``wall_time`` (default: the newest frame's timestamp).

        Trends are carried as ``trend_points`` block means (see :class:`Trend`) to keep it small.
        """
        now = wall_time if wall_time is not None else self._last_ts
        fps, load = self._rates(now) if now is not None else (0.0, None)
        rtf, rtf_mean = self._rtf()
        unprod_split = self._split()
        drives = []
        for i in range(N_DRIVES):
            tq, sw, pos, emcy, ich = self._torque[i], self._sw[i], self._pos[i], self._emcy[i], self._ich[i]
            state = None
            if sw is not None:
                ps = decode_statusword(sw)
                state = ps.name if ps is not None else "UNDEFINED"
            unprod_i = unprod_split[i] if unprod_split is not None else None
            drives.append(
                DriveSnapshot(
                    drive=i + 1,
                    torque_permille=tq,
                    torque_nm=tq * self._nm_per_permille if tq is not None else None,
                    torque_limited=tq is not None and abs(tq) >= self._limit_permille,
                    controlword=self._cw[i],
                    statusword=sw,
                    state=state,
                    position_inc=pos,
                    angle_rad=pos * self._rad_per_inc if pos is not None else None,
                    s_channel=_opt(ich),
                    s_productive=ich - unprod_i if unprod_i is not None else None,
                    s_unproductive=unprod_i,
                    s_trend=self._ich_trend[i].points(),
                    emcy_code=emcy[0] if emcy else None,
                    emcy_name=emcy[2] if emcy else None,
                    emcy_register=emcy[1] if emcy else None,
                    nmt_state=self._nmt.get(f"DRIVE{i + 1}"),
                )
            )
        state = law = overruns = cycle = None
        if self._status is not None:
            c = self.message_set.frame("CTRL_STATUS")
            raw = dict(zip(c.signal_names, self._status, strict=True))
            state = c.signal("state").choices.get(raw["state"], str(raw["state"]))
            law = c.signal("law").choices.get(raw["law"], str(raw["law"]))
            if law == "other" and self.law_name:
                law = self.law_name
            overruns, cycle = raw["overruns"], raw["cycle"]
        s_channels = self.s_channels if self.s_channels is not None else law != "gpc"
        des, err, true_pt = self._des, self._err, self._true_pt
        have_est = des[0] == des[0] and err[0] == err[0]
        ctrl, true = self._ctrl, self._true
        now_err = self._running is not False  # stopped: no desired point, so no error "now"
        return MonitorSnapshot(
            wall_time=now,
            frames_total=self._frames,
            frames_per_s=fps,
            unknown_frames=self._unknown,
            unknown_ids=tuple(self._unknown_ids),
            bad_frames=self._bad,
            syncs=self._syncs,
            missing_tpdo1=self._missing,
            bitrate=self.bitrate,
            bus_load_observed=load,
            bus_load_configured=self.bus_load_configured,
            drives=tuple(drives),
            torque_limit_nm=self.scaling.arm_torque_limit,
            controller_state=state,
            law=law,
            overruns=overruns,
            cycle=cycle,
            s_unproductive=_opt(self._unprod),
            s_unproductive_trend=self._unprod_trend.points(),
            s_unproductive_split_norm=math.sqrt(sum(v * v for v in unprod_split)) if unprod_split else None,
            x_des=_opt(des[0]),
            y_des=_opt(des[1]),
            x_est=des[0] - err[0] if have_est else None,
            y_est=des[1] - err[1] if have_est else None,
            x_true=_opt(true_pt[0]),
            y_true=_opt(true_pt[1]),
            err_ctrl_x_um=_opt(ctrl.ex) if now_err else None,
            err_ctrl_y_um=_opt(ctrl.ey) if now_err else None,
            err_ctrl_um=_opt(ctrl.norm) if now_err else None,
            err_ctrl_max_um=ctrl.max if ctrl.count else None,
            err_ctrl_rms_um=ctrl.rms(),
            err_ctrl_trend_um=ctrl.trend.points(),
            err_true_x_um=_opt(true.ex) if now_err else None,
            err_true_y_um=_opt(true.ey) if now_err else None,
            err_true_um=_opt(true.norm) if now_err else None,
            err_true_max_um=true.max if true.count else None,
            err_true_rms_um=true.rms(),
            err_true_samples=true.count,
            err_true_trend_um=true.trend.points(),
            internal_torque=_opt(self._internal),
            internal_torque_trend=self._internal_trend.points(),
            rig_flags=self._rig_flags,
            sim_time=_opt(self._sim_time),
            real_time_factor=rtf,
            real_time_factor_mean=rtf_mean,
            nmt=tuple(sorted(self._nmt.items())),
            trend_seconds=self.trend_seconds,
            trend_period=self.trend_period,
            s_channels=s_channels,
        )
