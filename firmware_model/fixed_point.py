"""Fixed-point Q formats and saturating integer arithmetic, as the controller MCU does it.

Everything here works on plain Python ints that stand for two's-complement words of a stated
width (a :class:`QFormat`). Python ints never overflow, so the word width is modelled explicitly:
every operation computes the exact result first (as a Cortex-M4 does with its 64-bit
``SMULL``/``SMLAL`` accumulator) and then *saturates* it to the destination format (``SSAT`` /
``QADD``). Wrap-around never happens; every saturation that changes a value is reported to an
optional :class:`OverflowCounter`, which the firmware exposes in telemetry.

Rounding rule (one rule for the whole firmware model): **round half away from zero**.
It is symmetric (``round(-x) == -round(x)``), so a control law built from these operations is
odd-symmetric in its input and has no DC bias from rounding; on an MCU it costs a sign test, an
add and an arithmetic shift. :func:`shift_right_round`, :func:`mul_q` and
:meth:`QFormat.from_float` all use it; the error of one rounding is at most 0.5 LSB of the
destination format, and exactly 0.5 LSB only at ties.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = [
    "OverflowCounter",
    "QFormat",
    "add_sat",
    "mul_q",
    "saturate",
    "shift_left_sat",
    "shift_right_round",
    "sub_sat",
]


class OverflowCounter:
    """Counts saturation events, in total and per named site (e.g. ``"psd.s_channel"``).

    The counter is incremented only when saturation actually changed a value, so a non-zero
    count always means lost information. It is plain data (no locking): the firmware runs one
    control task.
    """

    __slots__ = ("by_site", "total")

    def __init__(self) -> None:
        self.total: int = 0
        self.by_site: dict[str, int] = {}

    def hit(self, site: str = "") -> None:
        """Record one saturation event at ``site``."""
        self.total += 1
        self.by_site[site] = self.by_site.get(site, 0) + 1

    def __getitem__(self, site: str) -> int:
        """Number of events recorded at ``site`` (0 if none)."""
        return self.by_site.get(site, 0)

    def snapshot(self) -> dict[str, int]:
        """A copy of the per-site counts, for telemetry and tests."""
        return dict(self.by_site)

    def reset(self) -> None:
        """Clear all counts."""
        self.total = 0
        self.by_site.clear()

    def __repr__(self) -> str:
        return f"OverflowCounter(total={self.total}, by_site={self.by_site!r})"


@dataclass(frozen=True, slots=True)
class QFormat:
    """A fixed-point format: ``word_bits``-bit two's-complement (or unsigned) word with
    ``frac_bits`` fraction bits. The real value of a raw integer ``r`` is ``r * 2**-frac_bits``.

    ``str(QFormat(32, 16))`` is ``"Q15.16"`` (integer bits exclude the sign bit, ARM notation);
    unsigned formats print as ``"UQ16.16"``.
    """

    word_bits: int
    frac_bits: int
    signed: bool = True
    min_raw: int = field(init=False, repr=False, compare=False)
    max_raw: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.word_bits < (2 if self.signed else 1):
            raise ValueError(f"word_bits must be >= {2 if self.signed else 1}, got {self.word_bits}")
        if self.frac_bits < 0:
            raise ValueError(f"frac_bits must be >= 0, got {self.frac_bits}")
        if self.signed:
            lo, hi = -(1 << (self.word_bits - 1)), (1 << (self.word_bits - 1)) - 1
        else:
            lo, hi = 0, (1 << self.word_bits) - 1
        object.__setattr__(self, "min_raw", lo)
        object.__setattr__(self, "max_raw", hi)

    @property
    def lsb(self) -> float:
        """Value of one raw step, ``2**-frac_bits``."""
        return 2.0**-self.frac_bits

    @property
    def int_bits(self) -> int:
        """Integer bits excluding the sign bit (may be negative for e.g. Q-8.39)."""
        return self.word_bits - self.frac_bits - (1 if self.signed else 0)

    def __str__(self) -> str:
        return f"{'Q' if self.signed else 'UQ'}{self.int_bits}.{self.frac_bits}"

    def from_float(self, x: float, counter: OverflowCounter | None = None, site: str = "") -> int:
        """Quantise ``x`` to a raw integer: exact round half away from zero, then saturate.

        Scaling and overflow: the result is ``round(x * 2**frac_bits)`` computed exactly (no
        intermediate float rounding), so ``|to_float(r) - x| <= lsb / 2`` whenever ``x`` lies in
        ``[min_raw, max_raw] * lsb``. Values outside saturate to ``min_raw``/``max_raw`` and are
        counted at ``site``; ``±inf`` saturates too. NaN has no meaningful fixed-point value and
        raises ``ValueError``.
        """
        if math.isnan(x):
            raise ValueError(f"cannot convert NaN to {self}")
        if math.isinf(x):
            raw = self.max_raw + 1 if x > 0 else self.min_raw - 1
        else:
            try:
                y = math.ldexp(abs(x), self.frac_bits)  # exact: scaling by a power of two
            except OverflowError:  # |x| * 2**frac_bits beyond float range: far outside any word
                y = math.inf
            if math.isinf(y):
                raw = self.max_raw + 1 if x > 0 else self.min_raw - 1
            else:
                whole = math.floor(y)
                raw = whole + (1 if y - whole >= 0.5 else 0)  # y - whole is exact for y >= 0
                if x < 0:
                    raw = -raw
        return saturate(raw, self, counter, site)

    def to_float(self, raw: int) -> float:
        """Real value of ``raw`` (exact for words up to 53 bits)."""
        return math.ldexp(raw, -self.frac_bits)


def saturate(raw: int, fmt: QFormat, counter: OverflowCounter | None = None, site: str = "") -> int:
    """Clamp ``raw`` to the range of ``fmt``.

    Scaling and overflow: no scaling; the fraction bits of ``raw`` must already be those of
    ``fmt``. Results are in ``[fmt.min_raw, fmt.max_raw]``; a value outside is replaced by the
    nearer bound and one event is counted at ``site`` (``SSAT`` semantics).
    """
    if raw > fmt.max_raw:
        if counter is not None:
            counter.hit(site)
        return fmt.max_raw
    if raw < fmt.min_raw:
        if counter is not None:
            counter.hit(site)
        return fmt.min_raw
    return raw


def add_sat(a: int, b: int, fmt: QFormat, counter: OverflowCounter | None = None, site: str = "") -> int:
    """Saturating ``a + b`` of two raw values in ``fmt``.

    Scaling and overflow: operands and result share ``fmt``'s fraction bits, so the sum is exact;
    it is computed in a wider accumulator and saturated to ``fmt`` (``QADD`` for Q31). A
    saturation is counted at ``site``.
    """
    return saturate(a + b, fmt, counter, site)


def sub_sat(a: int, b: int, fmt: QFormat, counter: OverflowCounter | None = None, site: str = "") -> int:
    """Saturating ``a - b`` of two raw values in ``fmt``.

    Scaling and overflow: as :func:`add_sat`; note that in a signed format ``0 - min_raw``
    saturates to ``max_raw`` (the one asymmetric case of two's complement) and is counted.
    """
    return saturate(a - b, fmt, counter, site)


def shift_right_round(value: int, n: int) -> int:
    """``value / 2**n`` rounded to the nearest integer, ties away from zero.

    Scaling and overflow: removes ``n`` fraction bits; the error is at most 0.5 LSB of the result
    and exactly 0.5 only at ties, which go away from zero (``-3 >> 1`` gives ``-2``, ``3 >> 1``
    gives ``2``), so the operation is odd-symmetric. The magnitude never grows, so it cannot
    overflow; ``n == 0`` returns ``value`` unchanged. ``n < 0`` raises ``ValueError``.
    """
    if n <= 0:
        if n == 0:
            return value
        raise ValueError(f"shift count must be >= 0, got {n}")
    half = 1 << (n - 1)
    if value >= 0:
        return (value + half) >> n
    return -((half - value) >> n)


def shift_left_sat(
    value: int, n: int, fmt: QFormat, counter: OverflowCounter | None = None, site: str = ""
) -> int:
    """``value * 2**n`` saturated to ``fmt``.

    Scaling and overflow: adds ``n`` fraction bits (or scales by ``2**n``) exactly; a result
    outside ``fmt`` saturates and is counted at ``site``. ``n < 0`` raises ``ValueError`` (use
    :func:`shift_right_round` to drop bits).
    """
    if n < 0:
        raise ValueError(f"shift count must be >= 0, got {n}")
    return saturate(value << n, fmt, counter, site)


def mul_q(
    a: int,
    fmt_a: QFormat,
    b: int,
    fmt_b: QFormat,
    out_fmt: QFormat,
    counter: OverflowCounter | None = None,
    site: str = "",
) -> int:
    """Product of raw ``a`` (in ``fmt_a``) and raw ``b`` (in ``fmt_b``), as a raw value of ``out_fmt``.

    Scaling and overflow: the exact product has ``fmt_a.frac_bits + fmt_b.frac_bits`` fraction
    bits and ``fmt_a.word_bits + fmt_b.word_bits`` bits of width (for two 32-bit operands: the
    64-bit ``SMULL`` result, which cannot overflow). It is then brought to ``out_fmt.frac_bits``
    by :func:`shift_right_round` (error <= 0.5 LSB of ``out_fmt``, ties away from zero) or, if
    ``out_fmt`` has more fraction bits, by an exact left shift; finally it is saturated to
    ``out_fmt`` and a saturation is counted at ``site``.
    """
    shift = fmt_a.frac_bits + fmt_b.frac_bits - out_fmt.frac_bits
    prod = a * b
    prod = shift_right_round(prod, shift) if shift >= 0 else prod << -shift
    return saturate(prod, out_fmt, counter, site)
