"""driver.EndRule after a firmware stop: the drives done stopping (from the wire, or in-process the
axes at rest), the silence of the drives, STOP_LIMIT (h-rig's quick stop brakes: a stop takes longer
than the watchdog time)."""

from __future__ import annotations

from types import SimpleNamespace

from firmware_model.cycle import Mode
from redpar_hil.runners.driver import STOP_LIMIT, EndRule

TS = 0.002
QUICK_STOP_ACTIVE = 0x0007  # statusword pattern (CiA 402)
AT_STANDSTILL = QUICK_STOP_ACTIVE | 1 << 10  # bit 10: standstill reached
SWITCH_ON_DISABLED = 0x0040
RIG = SimpleNamespace(rpdo_timeout=5, sync_timeout=3)


class FakeDriver:
    """What EndRule reads of a ControllerDriver."""

    def __init__(self) -> None:
        self.n = 0
        self.firmware = SimpleNamespace(status=SimpleNamespace(mode=Mode.RUNNING, k=0))
        self.expected = SimpleNamespace(tpdo1={1: 0x181, 2: 0x182, 3: 0x183, 4: 0x184})
        self.words: dict[int, int] = {}

    @property
    def stopped(self) -> bool:
        return self.firmware.status.mode in (Mode.QUICK_STOP, Mode.FAULT)

    def reported_statuswords(self) -> dict[int, int]:
        return dict(self.words)

    def period(self, rule: EndRule, mode: Mode = Mode.RUNNING, words: dict[int, int] | None = None) -> bool:
        self.firmware.status.mode = mode
        self.firmware.status.k = self.n
        self.words = words or {}
        done = rule(self)
        self.n += 1
        return done


def _all(word: int) -> dict[int, int]:
    return dict.fromkeys((0x181, 0x182, 0x183, 0x184), word)


def test_for_rig_takes_the_watchdog_grace_and_stop_limit() -> None:
    rule = EndRule.for_rig(None, RIG, TS)
    assert rule.grace == 7
    assert rule.limit == round(STOP_LIMIT / TS) == 1000


def test_from_the_wire_a_braking_drive_is_waited_for_until_its_standstill() -> None:
    rule = EndRule.for_rig(None, RIG, TS)
    d = FakeDriver()
    assert not d.period(rule)
    for _ in range(50):  # braking for longer than the grace: every drive still reports
        assert not d.period(rule, Mode.QUICK_STOP, _all(QUICK_STOP_ACTIVE))
    words = _all(AT_STANDSTILL) | {0x183: SWITCH_ON_DISABLED}
    assert not d.period(rule, Mode.QUICK_STOP, words | {0x184: QUICK_STOP_ACTIVE})
    assert d.period(rule, Mode.QUICK_STOP, words)


def test_from_the_wire_silent_drives_end_it_after_the_grace() -> None:
    rule = EndRule.for_rig(None, RIG, TS)
    d = FakeDriver()
    d.period(rule)
    assert not d.period(rule, Mode.FAULT, _all(QUICK_STOP_ACTIVE))  # stopped here, drives heard
    ended = next(i for i in range(100) if d.period(rule, Mode.FAULT))
    assert ended == rule.grace - 1  # the grace counted from the last period a drive was heard


def test_in_process_the_axes_at_rest_decide_and_stop_limit_bounds_it() -> None:
    rest = [False]
    rule = EndRule.for_rig(None, RIG, TS, at_rest=lambda: rest[0])
    d = FakeDriver()
    d.period(rule)
    for _ in range(100):  # the wire says done and goes silent: the true axes still move
        assert not d.period(rule, Mode.QUICK_STOP, {})
    rest[0] = True
    assert d.period(rule, Mode.QUICK_STOP)
    rest[0] = False
    rule = EndRule.for_rig(None, RIG, TS, at_rest=lambda: False)
    d = FakeDriver()
    d.period(rule)
    ended = next(i for i in range(2000) if d.period(rule, Mode.QUICK_STOP, _all(AT_STANDSTILL)))
    assert ended == rule.limit  # i = 0 is the period of the stop


def test_without_stop_on_fault_a_stopped_run_goes_on_to_its_periods() -> None:
    rule = EndRule.for_rig(20, RIG, TS, stop_on_fault=False)
    d = FakeDriver()
    ended = next(i for i in range(100) if d.period(rule, Mode.RUNNING if i < 5 else Mode.FAULT, _all(0x40)))
    assert ended == 20
