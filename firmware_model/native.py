"""The C firmware (firmware/) behind the model's interface: `CFirmware` is a drop-in for
`cycle.Firmware` - the same two entry points, the same status, the same stop reasons - whose cyclic
step is the C, built for the host by cffi (firmware/build_ffi.py; the ordinary install builds it
where a C compiler exists).

The configuration struct is filled here from the objects the model is built with (the message set,
the law's coefficients and constant factors, the nominal mechanism, the cycle settings), so model
and C run on the same numbers; tests hold their frames, recordings and stage results equal bit for
bit (tests/test_firmware_c.py).  The boot-up of the drives over SDO stays in Python (boot.py): during
it the C decodes and supervises, the model's `BootMaster` talks SDO.  What the C does not have -
the float64 reference arithmetic, the constrained (QP) GPC, the anti-backlash preload on a PSD law
(antibacklash.Preloaded), a user's own law - is refused with one line (`unsupported`).
"""

from __future__ import annotations

import importlib
import importlib.util
import struct
from collections.abc import Iterable
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from .boot import BootConfig, BootMaster
from .cia402 import PowerState
from .codec import FrameCodec, MessageSet
from .cycle import Firmware, FirmwareSettings, Frame, Mode
from .elementary import FIRMWARE
from .fixed_point import OverflowCounter
from .friction import FrictionModel, mean_constants
from .laws.base import ControlLaw, LawOutput, Reference
from .mechanism import Mechanism, WorkspaceError
from .stops import Stop, StopCode
from .units import DriveScaling

__all__ = ["IMPLEMENTATIONS", "CFirmware", "FirmwareUnavailable", "available", "unsupported"]

IMPLEMENTATIONS = ("model", "c")
_FRAME = struct.Struct("<IB8s3x")  # fw_can_frame_t: COB-ID, DLC, 8 data bytes, padding
_MAX_IN = 256  # frames handed to the C per call
MAX_HORIZON = 40  # FW_GPC_MAX_HORIZON
_FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "firmware"


class FirmwareUnavailable(RuntimeError):
    """The C firmware cannot run here; the message says why and how to get it."""


@cache
def _load() -> tuple[Any, Any]:
    try:
        module = importlib.import_module("firmware_model._firmware_c")
    except ImportError as exc:
        raise FirmwareUnavailable(
            "the C firmware is not built here (no C compiler when the package was installed: install gcc, "
            f"then `make firmware`; {exc})"
        ) from None
    ffi, lib = module.ffi, module.lib
    built = ffi.string(lib.fw_source_hash).decode()
    if (_FIRMWARE_DIR / "build_ffi.py").is_file():  # a checkout: the build must be of its sources
        spec = importlib.util.spec_from_file_location("_fw_build_ffi", _FIRMWARE_DIR / "build_ffi.py")
        if spec is not None and spec.loader is not None:
            builder = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(builder)
            if builder.source_hash() != built:
                raise FirmwareUnavailable(
                    f"the C firmware was built from other sources than {_FIRMWARE_DIR}: `make firmware`"
                )
    return ffi, lib


def available() -> str | None:
    """None if the C firmware runs here, else why not (one line)."""
    try:
        _load()
    except FirmwareUnavailable as exc:
        return str(exc)
    return None


def unsupported(
    law: str,
    arithmetic: str,
    *,
    user_law: bool = False,
    gpc_qp: bool = False,
    horizon: int = 0,
    anti_backlash: bool = False,
) -> str | None:
    """Why a configuration cannot run on the C firmware (None: it can): what is in the model only."""
    if user_law:
        return f'the law {law!r} is a user\'s own law: it runs in the model only (implementation = "model")'
    if anti_backlash:
        return (
            "the anti-backlash preload on a PSD law ([controller] anti_backlash_preload: "
            "antibacklash.Preloaded, the null space of R1ᵀ by an SVD) runs in the model only"
        )
    if arithmetic != "fixed":
        return (
            'the C firmware runs the target\'s datapath, arithmetic = "fixed" '
            "(the float64 reference is the model's)"
        )
    if law == "gpc" and gpc_qp:
        return "the constrained GPC (constrained, anti_backlash_preload: the QP) runs in the model only"
    if law == "gpc" and horizon > MAX_HORIZON:
        return f"the C firmware's GPC holds a horizon of up to {MAX_HORIZON}, got {horizon}"
    return None


class CFirmware:
    """`cycle.Firmware`'s interface, the C step inside (see the module docstring).

    Built with the same arguments as `Firmware`; the law object is the model's (its coefficients and
    constant factors fill the configuration, its ``name`` and flags are read), but it never steps."""

    implementation = "c"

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
        ffi, lib = _load()
        self._ffi, self._lib = ffi, lib
        # the model's cycle, never stepped: its settings, derived constants and boot-up master
        model = Firmware(
            messages, law, reference, mechanism, scaling, period, settings, precision, counter, friction, boot
        )
        self._model = model
        self.law, self.reference, self.mechanism, self.scaling = law, reference, mechanism, scaling
        self.period, self.settings = period, model.settings
        self.counter = model.counter
        self.boot = model.boot
        self._messages = messages
        self._boot_ids = model._boot_ids
        hb = [messages.frame(f"HEARTBEAT_DRIVE{i}") for i in range(1, 5)]
        self._hb_dlc = {c.frame_id: c.length for c in hb}  # decodable heartbeats go to the boot-up too
        self.feedback_ids = model.feedback_ids
        self.law_id = model.law_id
        why = _unsupported_parts(law, mechanism, precision, reference)
        if why:
            raise ValueError(why)
        positions, end = reference.table()  # type: ignore[attr-defined]
        self._ref = ffi.from_buffer("double[]", _c_doubles(positions))
        self._cfg = ffi.new("fw_config_t *")
        _fill_config(ffi, self._cfg, model, law, mechanism, scaling, period, friction, len(positions), end)
        self._st = ffi.new("fw_state_t *")
        lib.fw_init(self._st, self._cfg, self._ref)
        # the frames in and out as packed bytes over the C arrays (struct.pack_into / iter_unpack: one
        # call per frame instead of one per field)
        if ffi.sizeof("fw_can_frame_t") != _FRAME.size:
            raise FirmwareUnavailable("the C firmware's fw_can_frame_t is not 16 bytes: rebuild it")
        self._in_bytes = bytearray(_FRAME.size * _MAX_IN)
        self._in = ffi.cast("fw_can_frame_t *", ffi.from_buffer(self._in_bytes))
        self._out = ffi.new("fw_can_frame_t[]", lib.FW_MAX_FRAMES)
        self._out_bytes = ffi.buffer(self._out)
        self._fb = ffi.new("fw_feedback_t *")
        self._boot_text = ""
        self._external_text = ""
        self.status = CStatus(self)

    # ------------------------------------------------------------------ operator actions
    def fault_reset(self) -> None:
        """As `Firmware.fault_reset`: the drives fault-reset and enabled again (the boot-up again if
        it had not finished)."""
        st = self._st
        if st.mode not in (self._lib.FW_MODE_QUICK_STOP, self._lib.FW_MODE_FAULT):
            return
        reboot = self.boot is not None and not self.boot.done
        if reboot:
            assert self.boot is not None
            self.boot = BootMaster(self.boot.config, self._messages)
        self._boot_text = ""
        self._lib.fw_fault_reset(st, 1 if reboot else 0)

    def note_overrun(self) -> None:
        self._lib.fw_note_overrun(self._st)

    def quick_stop(self, reason: Stop | str) -> None:
        """As `Firmware.quick_stop` from outside the cycle: the drives stop from the next period on."""
        if self._st.mode not in (self._lib.FW_MODE_QUICK_STOP, self._lib.FW_MODE_FAULT):
            self._external_text = reason if isinstance(reason, str) else reason.reason
            self._lib.fw_stop_external(self._st)

    # ------------------------------------------------------------------ the two entry points
    def start_period(self) -> list[Frame]:
        """Frames to send at the period boundary (the boot-up master's first, during the boot-up)."""
        out: list[Frame] = []
        if self.boot is not None and self._st.mode == self._lib.FW_MODE_INIT:
            out += self.boot.start_frames()
        n = self._lib.fw_start_period(self._st, self._out)
        return out + self._frames(n)

    def finish_period(self, received: Iterable[Frame]) -> list[Frame]:
        """Decode this period's feedback, run the C step, and return the frames to send."""
        lib, st, buf, packed = self._lib, self._st, self._in, self._in_bytes
        boot = self.boot if st.mode == lib.FW_MODE_INIT else None
        n_in = 0
        pack = _FRAME.pack_into
        for frame_id, data in received:
            if boot is not None:
                if frame_id in self._boot_ids:
                    boot.on_frame(frame_id, data)
                    continue
                if self._hb_dlc.get(frame_id) == len(data):
                    boot.on_frame(frame_id, data)
            if n_in == _MAX_IN:  # more than a period ever carries: decode what came so far
                lib.fw_decode(st, buf, n_in, self._fb)
                lib.fw_react(st, self._fb)
                n_in = 0
            pack(packed, n_in * 16, frame_id, min(len(data), 255), bytes(data[:8]))
            n_in += 1
        if boot is None:
            return self._frames(lib.fw_finish_period(st, buf, n_in, self._out))
        lib.fw_decode(st, buf, n_in, self._fb)
        lib.fw_react(st, self._fb)
        if st.hb_boot_lost:  # the heartbeat consumer during the boot-up: the boot-up fails
            lost = Stop(StopCode.HEARTBEAT_LOST, st.hb_boot_lost, (st.hb_boot_since, self._model._hb_timeout))
            boot.error = boot.error or f"boot-up: {lost.reason}"
            st.hb_boot_lost = 0
        if st.mode != lib.FW_MODE_INIT:  # stopped by what the frames reported
            return self._frames(lib.fw_control(st, self._fb, self._out))
        out = boot.step()
        result = lib.FW_BOOT_FAILED if boot.error else lib.FW_BOOT_DONE if boot.done else lib.FW_BOOT_BUSY
        if boot.error:
            self._boot_text = boot.error
        return out + self._frames(lib.fw_boot_period(st, result, self._out))

    def _frames(self, n: int) -> list[Frame]:
        raw = self._out_bytes[: n * 16]
        return [(fid, data[:dlc]) for fid, dlc, data in _FRAME.iter_unpack(raw)]


class CStatus:
    """`cycle.FirmwareStatus`, read from the C state (plain values, as the model's)."""

    def __init__(self, fw: CFirmware) -> None:
        self._fw = fw
        self._st = fw._st
        lib = fw._lib
        self._modes = {getattr(lib, f"FW_MODE_{m.name}"): m for m in Mode}
        self._output_key = -1
        self._output: LawOutput | None = None
        self._stop_key: tuple[int, ...] | None = None
        self._stop: Stop | None = None

    @property
    def mode(self) -> Mode:
        return self._modes[self._st.mode]

    @property
    def periods(self) -> int:
        return int(self._st.periods)

    @property
    def k(self) -> int:
        return int(self._st.k)

    @property
    def enable_periods(self) -> int:
        return int(self._st.enable_periods)

    @property
    def missing(self) -> list[int]:
        return list(self._st.missing)

    @property
    def missing_total(self) -> int:
        return int(self._st.missing_total)

    @property
    def rejected_frames(self) -> int:
        return int(self._st.rejected_frames)

    @property
    def foreign_frames(self) -> int:
        return int(self._st.foreign_frames)

    @property
    def overruns(self) -> int:
        return int(self._st.overruns)

    @property
    def torque_limited(self) -> list[int]:
        return list(self._st.torque_limited)

    @property
    def boot_periods(self) -> int:
        return int(self._st.boot_periods)

    @property
    def drive_states(self) -> list[PowerState | None]:
        return [None if s < 0 else PowerState(s) for s in self._st.drive_states]

    @property
    def q_inc(self) -> tuple[int, ...] | None:
        return tuple(self._st.q_inc) if self._st.q_valid else None

    @property
    def command(self) -> tuple[int, ...]:
        return tuple(self._st.command)

    @property
    def x_meas(self) -> tuple[float, float]:
        return tuple(self._st.x_meas)  # type: ignore[return-value]

    @property
    def x_est(self) -> tuple[float, float, float, float]:
        return tuple(self._st.x_est)  # type: ignore[return-value]

    @property
    def forward_residual(self) -> float:
        return float(self._st.forward_residual)

    @property
    def last_output(self) -> LawOutput | None:
        key = self._st.outputs  # counts the periods the law ran (0: it has not yet)
        if not key:
            return None
        if key != self._output_key:
            o = self._st.output
            self._output = LawOutput(
                tuple(o.torque),
                tuple(o.x_des),
                tuple(o.s_channel),
                float(o.s_unproductive),  # type: ignore[arg-type]
            )
            self._output_key = key
        return self._output

    @property
    def stop(self) -> Stop | None:
        s = self._st.stop
        if s.code == 0:
            return None
        key = (s.code, s.drive, *s.ints, *s.reals, *s.states, s.workspace.kind, s.workspace.arm)
        if key != self._stop_key:
            self._stop, self._stop_key = self._make_stop(s), key
        return self._stop

    @property
    def stop_reason(self) -> str:
        stop = self.stop
        return stop.reason if stop is not None else ""

    def _make_stop(self, s: Any) -> Stop:
        code = StopCode(s.code)
        if code is StopCode.BOOT:
            return Stop(code, text=self._fw._boot_text)
        if code is StopCode.EXTERNAL:
            return Stop(code, text=self._fw._external_text)
        workspace = None
        if code in (StopCode.SINGULAR, StopCode.PREDICTION, StopCode.REFERENCE):
            ws, mech = s.workspace, self._fw.mechanism
            arm = int(ws.arm)
            if ws.kind == self._fw._lib.FW_WS_REACH:
                _, _, l1, l2 = mech._arms[arm]
                workspace = WorkspaceError("reach", ws.x, ws.y, arm, ws.value, (l1, l2))
            else:
                workspace = WorkspaceError("singular", ws.x, ws.y, arm, ws.value, (mech.min_sin_elbow,))
        return Stop(
            code,
            int(s.drive),
            tuple(int(v) for v in s.ints),
            tuple(float(v) for v in s.reals),
            tuple(int(v) for v in s.states),
            workspace,
        )


# ---------------------------------------------------------------------- the configuration
def _unsupported_parts(law: Any, mechanism: Mechanism, precision: str, reference: Any) -> str | None:
    from .antibacklash import Preloaded
    from .laws.centralized import CentralizedPSD
    from .laws.decentralized import DecentralizedPSD
    from .laws.gpc import GPCLaw

    if isinstance(law, Preloaded):
        return unsupported(law.name, "fixed", anti_backlash=True)
    if not isinstance(law, DecentralizedPSD | CentralizedPSD | GPCLaw):
        return unsupported(getattr(law, "name", "?"), "fixed", user_law=True)
    fixed = precision == "float32" and (
        law.gpc.settings.precision == "float32" if isinstance(law, GPCLaw) else law.fixed
    )
    if not fixed:
        return unsupported(law.name, "float")
    if isinstance(law, GPCLaw):
        why = unsupported("gpc", "fixed", gpc_qp=law.gpc.settings.uses_qp, horizon=law.gpc.horizon)
        if why:
            return why
    if mechanism.functions is not FIRMWARE:
        return (
            "the C firmware computes the kinematics with the firmware's own functions: "
            "build the mechanism with elementary.FIRMWARE"
        )
    if not hasattr(reference, "table"):
        return "the C firmware reads the reference as a table: it needs a table() (laws/base.Reference)"
    return None


def _c_doubles(positions: Any) -> Any:
    return np.ascontiguousarray(positions, dtype=np.float64)


def _field(f: Any, codec: FrameCodec, name: str) -> None:
    spec = codec.signal(name)
    f.start, f.length, f.is_signed = spec.start, spec.length, 1 if spec.signed else 0


def _scaled(s: Any, codec: FrameCodec, name: str) -> None:
    spec = codec.signal(name)
    _field(s.field, codec, name)
    s.scale, s.offset = spec.scale, spec.offset
    s.lo, s.hi = spec.raw_range


def _frame(f: Any, codec: FrameCodec) -> None:
    f.id, f.dlc = codec.frame_id, codec.length


_FEEDBACK_FRAMES = (("tpdo1", "TPDO1"), ("tpdo2", "TPDO2"), ("emcy", "EMCY"), ("heartbeat", "HEARTBEAT"))


def _fill_config(
    ffi: Any,
    cfg: Any,
    model: Firmware,
    law: Any,
    mechanism: Mechanism,
    scaling: DriveScaling,
    period: float,
    friction: FrictionModel | None,
    n_ref: int,
    ref_end: int,
) -> None:
    from .laws.centralized import FORCE_LSB, POSITION_LSB, CentralizedPSD
    from .laws.decentralized import DecentralizedPSD

    s = model.settings
    cfg.magic, cfg.version, cfg.size = 0x52504657, 1, ffi.sizeof("fw_config_t")
    cfg.ts = period
    cfg.telemetry_divider = s.telemetry_divider
    cfg.heartbeat_periods = s.heartbeat_periods
    cfg.enable_timeout = s.enable_timeout
    cfg.max_missing = s.max_missing
    cfg.heartbeat_timeout = model._hb_timeout
    cfg.following_periods = s.following_error_periods
    cfg.boot_external = 1 if model.boot is not None else 0
    cfg.uses_estimate = 1 if model._estimate else 0
    cfg.max_jump = model._max_jump
    cfg.workspace_limit = s.workspace_half_width + s.workspace_margin
    cfg.max_forward_residual = s.max_forward_residual
    cfg.following_window = s.following_error_window
    cfg.rad_per_increment = scaling.rad_per_increment
    cfg.nm_per_permille = scaling.nm_per_permille
    cfg.limit_permille = scaling.limit_permille
    cfg.ref_samples, cfg.ref_end = n_ref, ref_end
    # the wire, from the DBC, every field by its signal name
    m, w = model._messages, cfg.wire
    for i in range(4):
        for attr, name in (
            ("tpdo1", "TPDO1"),
            ("tpdo2", "TPDO2"),
            ("emcy", "EMCY"),
            ("heartbeat", "HEARTBEAT"),
        ):
            _frame(getattr(w, attr)[i], m.frame(f"{name}_DRIVE{i + 1}"))
        _field(w.statusword[i], m.frame(f"TPDO1_DRIVE{i + 1}"), "statusword")
        _field(w.position[i], m.frame(f"TPDO1_DRIVE{i + 1}"), "position_actual")
        _field(w.emcy_code[i], m.frame(f"EMCY_DRIVE{i + 1}"), "error_code")
        _field(w.hb_state[i], m.frame(f"HEARTBEAT_DRIVE{i + 1}"), "nmt_state")
        rpdo = m.frame(f"RPDO1_DRIVE{i + 1}")
        _frame(w.rpdo1[i], rpdo)
        _field(w.controlword[i], rpdo, "controlword")
        _field(w.target_torque[i], rpdo, "target_torque")
    for attr, name in (
        ("nmt", "NMT"),
        ("sync", "SYNC"),
        ("heartbeat_ctrl", "HEARTBEAT_CONTROLLER"),
        ("schannel", "CTRL_SCHANNEL"),
        ("tracking", "CTRL_TRACKING"),
        ("status", "CTRL_STATUS"),
    ):
        _frame(getattr(w, attr), m.frame(name))
    _field(w.nmt_command, m.frame("NMT"), "command")
    _field(w.nmt_node, m.frame("NMT"), "node_id")
    _field(w.sync_counter, m.frame("SYNC"), "counter")
    _field(w.hb_ctrl_state, m.frame("HEARTBEAT_CONTROLLER"), "nmt_state")
    sch, trk, sta = m.frame("CTRL_SCHANNEL"), m.frame("CTRL_TRACKING"), m.frame("CTRL_STATUS")
    for i in range(4):
        _scaled(w.s_channel[i], sch, f"s_channel_{i + 1}")
    for attr in ("x_des", "y_des", "err_x", "err_y"):
        _scaled(getattr(w, attr), trk, attr)
    for attr, name in (
        ("st_state", "state"),
        ("st_law", "law"),
        ("st_overruns", "overruns"),
        ("st_unproductive", "s_unproductive"),
        ("st_cycle", "cycle"),
    ):
        _scaled(getattr(w, attr), sta, name)
    for index, mode in enumerate(("INIT", "ENABLING", "RUNNING", "QUICK_STOP", "FAULT")):
        w.mode_raw[index] = Mode[mode].value
    w.law_raw = model.law_id
    # the mechanism the controller knows
    mech = cfg.mech
    for i, (bx, by, l1, l2) in enumerate(mechanism._arms):
        mech.bx[i], mech.by[i], mech.l1[i], mech.l2[i] = bx, by, l1, l2
    if mechanism._coef is not None:
        for i, (a, b, c) in enumerate(mechanism._coef):
            mech.a[i], mech.b[i], mech.c[i] = a, b, c
    mech.end_effector_mass = mechanism.masses.end_effector_mass if mechanism.masses else 0.0
    mech.min_sin_elbow = mechanism.min_sin_elbow
    mech.elbow = mechanism.geometry.elbow
    # the estimator
    est = model.estimator
    e = cfg.estimator
    e.kx, e.kv, e.kb = (float(v) for v in (est._kx, est._kv, est._kb))
    e.ts, e.half_ts2 = float(est._ts), float(est._half_ts2)
    e.friction = 1 if est._friction_mean is not None else 0
    if friction is not None:
        _fill_friction(cfg.friction, friction)
    # the law
    if isinstance(law, DecentralizedPSD):
        cfg.law = 0
        cfg.projection = 1 if law.settings.projection else 0
        _fill_psd(cfg.psd[0], law.coefficients)
    elif isinstance(law, CentralizedPSD):
        cfg.law = 1
        for j in range(2):
            _fill_psd(cfg.psd[j], law.coefficients[j])
        cfg.position_lsb, cfg.force_lsb = POSITION_LSB, FORCE_LSB
    else:
        cfg.law = 2
        _fill_gpc(cfg.gpc, law)
        if law.gpc.friction is not None:
            _fill_friction(cfg.friction, law.gpc.friction)


def _fill_psd(c: Any, coef: Any) -> None:
    c.kp, c.ki_ts, c.kd_a, c.kd_b = coef.kp, coef.ki_ts, coef.kd_a, coef.kd_b
    c.limit, c.limit_raw = coef.limit, coef.limit_raw
    c.sh_p, c.sh_i, c.sh_b = coef.sh_p, coef.sh_i, coef.sh_b
    c.h_p, c.h_i, c.h_b = coef.h_p, coef.h_i, coef.h_b
    c.nm_per_unit = coef.nm_per_permille


def _fill_friction(f: Any, friction: FrictionModel) -> None:
    half_b, tc, inv_band, _half, _two, narrow, sat = mean_constants(friction, "float32")
    f.coulomb, f.inv_band, f.half_viscous, f.narrow, f.sat_rate = (
        float(v) for v in (tc, inv_band, half_b, narrow, sat)
    )


def _fill_gpc(g: Any, law: Any) -> None:
    gpc = law.gpc
    n = gpc.horizon
    g.horizon = n
    g.soft_start_periods = max(0, law.soft_start_periods)
    g.friction = 1 if gpc.friction is not None else 0
    p = gpc._pt_t.ravel().tolist()  # P, row-major
    for i, v in enumerate(p):
        g.p[i] = v
    for i in range(n):
        g.q0s[i] = float(gpc._q0s_col[i, 0])
        g.sv2[i] = float(gpc._sv2[i])
        g.free_basis[2 * i] = float(gpc._free_basis_dt[i, 0])
        g.free_basis[2 * i + 1] = float(gpc._free_basis_dt[i, 1])
    g.lam = float(gpc._lam)
    g.ts, g.half_ts2 = float(gpc._ts), float(gpc._half_ts2)
    g.period_inverse = gpc.period_inverse
