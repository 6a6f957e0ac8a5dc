"""The paper's results through the full loop (issue 6): lockstep, reference trajectory, the
fixed-point firmware on CAN with quantisation and the one-period delay.

All comparison cases run once per session (a process pool, ~20 s); the tests pin the figures
with margins that would catch a regression, and check that docs/RESULTS.md is what
`redpar-hil compare --markdown docs/RESULTS.md` prints (to the printed digit: see below).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from redpar_hil.reports.compare import CaseResult, comparison_cases, markdown_table, run_cases

RESULTS_MD = Path(__file__).resolve().parents[1] / "docs" / "RESULTS.md"


@pytest.fixture(scope="session")
def results() -> dict[tuple[str, bool, str], CaseResult]:
    cases = comparison_cases()
    out = run_cases(cases, workers=2)
    return {(r.case.controller, r.case.tolerance > 0, r.case.arithmetic): r for r in out}


def test_every_run_completed(results) -> None:
    assert all(r.ended_by == "completed" for r in results.values()), {
        k: r.ended_by for k, r in results.items() if r.ended_by != "completed"
    }


def test_ideal_geometry_accuracy_matches_or_beats_the_paper(results) -> None:
    dec = results["decentralized", False, "fixed"].max_error
    cen = results["centralized", False, "fixed"].max_error
    gpc = results["gpc", False, "fixed"].max_error
    assert dec <= 1e-3 and cen <= 1e-3  # paper: ≈ 1e-3 m
    assert gpc <= 1e-5  # paper: ≈ 1e-5 m
    assert gpc * 20 <= min(dec, cen)
    # regression pins (measured: decentralized 167 µm, centralized 209 µm, GPC 3.2 µm)
    assert dec < 200e-6 and cen < 250e-6 and gpc < 5e-6


def test_windup_without_projection_and_its_removal_with_it(results) -> None:
    no_proj = results["decentralized_no_projection", True, "fixed"]
    proj = results["decentralized", True, "fixed"]
    assert no_proj.final_unproductive >= 3 * no_proj.unproductive_quarter  # keeps growing through the hold
    assert no_proj.final_unproductive > 10.0  # N·m (measured 38.8)
    assert proj.max_unproductive < 0.01 * no_proj.final_unproductive
    assert proj.final_internal < 0.2 * no_proj.final_internal  # measured 4.1 vs 42.8 N·m


def test_centralized_has_no_drive_level_windup_by_construction(results) -> None:
    cen = results["centralized", True, "fixed"]
    assert cen.max_unproductive < 1e-6
    assert cen.max_error < 1.2e-3  # measured 953 µm: the nominal model's geometric error dominates


@pytest.mark.parametrize("controller", ["decentralized", "decentralized_no_projection", "centralized", "gpc"])
@pytest.mark.parametrize("inaccurate", [False, True])
def test_fixed_and_float_arithmetic_agree_within_ten_percent(
    results, controller: str, inaccurate: bool
) -> None:
    fixed = results[controller, inaccurate, "fixed"].max_error
    flt = results[controller, inaccurate, "float"].max_error
    assert abs(fixed - flt) <= 0.1 * max(fixed, flt)


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
NOISE_FLOOR = 1e-6  # N·m: "final unprod. I" of the laws without S-channels is rounding noise (0 … 1e-12)


def _last_digit_unit(token: str) -> float:
    """One unit in the last printed digit of ``token`` ("167.0" → 0.1, "3.07e-19" → 1e-21)."""
    mantissa, _, exponent = token.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 10.0 ** (int(exponent or 0) - decimals)


def test_docs_table_is_what_the_command_prints(results) -> None:
    """Same rows, same text cells, every number within one unit of its last printed digit (another CPU or
    numpy build rounds the float paths in the last bits, which can move a value across a printing
    boundary) or below the noise floor. A real change of a figure moves it by far more."""
    ordered = [results[c.controller, c.tolerance > 0, c.arithmetic] for c in comparison_cases()]
    fresh = markdown_table(ordered).strip().splitlines()
    doc_lines = RESULTS_MD.read_text().splitlines()
    start = doc_lines.index(fresh[0])  # the header row
    documented = doc_lines[start : start + len(fresh)]
    assert len(documented) == len(fresh)
    for doc_row, new_row in zip(documented, fresh, strict=True):
        assert _NUMBER.sub("#", doc_row) == _NUMBER.sub("#", new_row), (doc_row, new_row)
        for a, b in zip(_NUMBER.findall(doc_row), _NUMBER.findall(new_row), strict=True):
            tol = max(_last_digit_unit(a), _last_digit_unit(b)) * 1.000001
            assert abs(float(a) - float(b)) <= tol or max(abs(float(a)), abs(float(b))) < NOISE_FLOOR, (
                a,
                b,
                doc_row,
            )
