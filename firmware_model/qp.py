"""Small dense convex QP at the control rate:  min ½uᵀHu + fᵀu  s.t.  lower ≤ u ≤ upper,
a_lower ≤ A·u ≤ a_upper.

The solver is DAQP (Arnström, Bemporad, Axehill 2022), a dual active-set method written for exactly
this case - the small dense QPs of linear MPC, solved every sample:

* it works on the dual of the problem in the coordinates where the Hessian is the identity
  (u = R⁻¹z with H = RᵀR), so each iteration adds or drops one constraint with a rank-one update of
  a small LDLᵀ factor, and an MPC QP whose constraints are mostly inactive ends in a few iterations;
* it is warm-startable: :class:`QPSolver` keeps one DAQP workspace for the loop and each solve
  starts from the previous sample's active set (``solve_qp`` takes ``dual_start`` instead);
* it is library-free C (also builds in single precision) with a fixed-memory workspace, i.e. it is
  what would run on the controller board; here we call its Python binding.

Its setup (Cholesky factorisation and triangular inverse of H) dominates the cost for the GPC's
4N×4N Hessian.  A caller that knows a factor of H⁻¹ already - the GPC knows the eigen-decomposition
of its Hessian in closed form - passes ``hessian_inverse_factor`` = L with H⁻¹ = L·Lᵀ: the problem
is then handed to DAQP in z = L⁻¹u, where the Hessian is the identity; DAQP detects the diagonal
Hessian and skips the factorisation.  (benchmarks/bench_gpc.py, anti-backlash QP at N = 20, 80
variables, 80 box constraints, ~40 active: ≈ 110 µs per solve this way against ≈ 260 µs with the
dense H; DAQP's own iterations take ≈ 20 µs of it, the rest is refreshing its data for the new A
and re-factorising the warm-started active set.)

Infeasible problems raise :class:`QPInfeasibleError`; any other failure (iteration limit, cycling,
a non-convex H) raises :class:`QPError` with DAQP's exit flag spelt out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import daqp
import numpy as np

__all__ = ["QPError", "QPInfeasibleError", "QPResult", "QPSolver", "solve_qp"]

_EXIT_FLAGS = {
    2: "soft optimal",
    1: "optimal",
    -1: "primal infeasible",
    -2: "cycling detected",
    -3: "unbounded",
    -4: "iteration limit reached",
    -5: "non-convex problem (H not positive definite)",
    -6: "initial working set overdetermined",
    -7: "time limit reached",
}


class QPError(RuntimeError):
    """The QP solver did not return an optimal solution."""

    def __init__(self, exitflag: int, message: str):
        super().__init__(message)
        self.exitflag = exitflag


class QPInfeasibleError(QPError):
    """No u satisfies the constraints (e.g. a lower bound above its upper bound)."""


@dataclass(frozen=True)
class QPResult:
    """Solution u, objective ½uᵀHu + fᵀu, the multipliers (one per bound, then one per row of A; > 0
    at an active upper, < 0 at an active lower bound), DAQP's iteration count and solve time (s)."""

    u: np.ndarray
    objective: float
    multipliers: np.ndarray
    iterations: int
    solve_time: float
    setup_time: float

    @property
    def active(self) -> np.ndarray:
        """Boolean mask of the active constraints (bounds first, then rows of A)."""
        return self.multipliers != 0.0


def _vector(v: float | Sequence[float] | np.ndarray | None, n: int, fill: float, name: str) -> np.ndarray:
    if v is None:
        return np.full(n, fill)
    out = np.broadcast_to(np.asarray(v, dtype=float), (n,)) if np.ndim(v) == 0 else np.asarray(v, float)
    if out.shape != (n,):
        raise ValueError(f"{name} must have {n} entries, got shape {out.shape}")
    return np.array(out, dtype=float)


class QPSolver:
    """A persistent DAQP workspace for a sequence of QPs of one size - the control loop's case.

    The first :meth:`solve` (or one after a size change or :meth:`reset`) sets DAQP up; later ones
    only update the data, and DAQP starts from the previous active set (warm start: from one sample
    to the next the active constraints barely change, so a solve takes a few iterations).  Plain
    data in, plain data out: nothing else is kept between calls."""

    def __init__(self, *, iter_limit: int = 1000, primal_tol: float = 1e-9):
        self.iter_limit = iter_limit
        self.primal_tol = primal_tol
        self.reset()

    def reset(self) -> None:
        """Drop the workspace (and with it the warm start)."""
        self._model: daqp.Model | None = None
        self._key: tuple[int, int, bool] | None = None
        self._hold: tuple[np.ndarray | None, ...] = ()

    def solve(
        self,
        H: np.ndarray | None,
        f: np.ndarray,
        lower: float | Sequence[float] | np.ndarray | None = None,
        upper: float | Sequence[float] | np.ndarray | None = None,
        A: np.ndarray | None = None,
        a_lower: float | Sequence[float] | np.ndarray | None = None,
        a_upper: float | Sequence[float] | np.ndarray | None = None,
        *,
        hessian_inverse_factor: np.ndarray | None = None,
    ) -> QPResult:
        """Minimise ½uᵀHu + fᵀu subject to lower ≤ u ≤ upper and a_lower ≤ A·u ≤ a_upper.

        Bounds may be scalars (all entries), vectors, or None (unbounded; ±inf entries work too).
        ``hessian_inverse_factor`` L (n×n, H⁻¹ = L·Lᵀ) replaces H (which may then be None): the
        solver works in z = L⁻¹u, where the Hessian is I, and needs no factorisation."""
        h_s, f_s, a_s, bupper, blower, factor, n, m = _prepare(
            H, f, lower, upper, A, a_lower, a_upper, hessian_inverse_factor
        )
        key = (n, m, factor is not None)
        if self._model is None or key != self._key:
            model = daqp.Model()
            h_s = np.eye(n) if h_s is None else h_s
            model.setup(h_s, f_s, a_s, bupper, blower, np.zeros(n + m, dtype=np.int32))
            settings = model.settings
            settings["iter_limit"] = self.iter_limit
            settings["primal_tol"] = self.primal_tol
            model.settings = settings
            self._model, self._key = model, key
        elif factor is None:  # (DAQP's update refuses an A without rows: bounds-only problems skip it)
            self._model.update(H=h_s, f=f_s, A=a_s if m else None, bupper=bupper, blower=blower)
        else:  # the Hessian stays I
            self._model.update(f=f_s, A=a_s, bupper=bupper, blower=blower)
        self._hold = (h_s, f_s, a_s, bupper, blower)  # DAQP may keep pointers into these
        z, fval, exitflag, info = self._model.solve()
        if exitflag not in (1, 2):
            self._model = None  # a failed workspace is not a warm start
        return _result(z, fval, exitflag, info, factor, n, m)


def _prepare(
    H: np.ndarray | None,
    f: np.ndarray,
    lower: Any,
    upper: Any,
    A: np.ndarray | None,
    a_lower: Any,
    a_upper: Any,
    hessian_inverse_factor: np.ndarray | None,
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, int, int]:
    """Check shapes and bounds, and form DAQP's data (in z = L⁻¹u when a factor is given)."""
    f = np.ascontiguousarray(f, dtype=float)
    n = f.shape[0]
    lo = _vector(lower, n, -np.inf, "lower")
    up = _vector(upper, n, np.inf, "upper")
    A = np.zeros((0, n)) if A is None else np.asarray(A, dtype=float)
    if A.ndim != 2 or A.shape[1] != n:
        raise ValueError(f"A must have {n} columns, got shape {A.shape}")
    m = A.shape[0]
    blower = np.concatenate((lo, _vector(a_lower, m, -np.inf, "a_lower")))
    bupper = np.concatenate((up, _vector(a_upper, m, np.inf, "a_upper")))
    bad = np.flatnonzero(blower > bupper)
    if bad.size:
        i = int(bad[0])
        raise QPInfeasibleError(
            -1, f"QP infeasible: constraint {i} has lower bound {blower[i]!r} above upper bound {bupper[i]!r}"
        )
    if hessian_inverse_factor is not None:
        L = np.ascontiguousarray(hessian_inverse_factor, dtype=float)
        if L.shape != (n, n):
            raise ValueError(f"hessian_inverse_factor must be {n}×{n}, got {L.shape}")
        # every bound becomes a general row L·z; DAQP then reads blower/bupper per row
        a_solver = np.ascontiguousarray(np.vstack((L, A @ L))) if m else L
        return None, L.T @ f, a_solver, bupper, blower, L, n, m  # H in z is I (formed only for a setup)
    if H is None:
        raise ValueError("give H or hessian_inverse_factor")
    h_solver = np.ascontiguousarray(H, dtype=float)
    if h_solver.shape != (n, n):
        raise ValueError(f"H must be {n}×{n}, got {h_solver.shape}")
    # with more bounds than rows of A, DAQP reads the first n as simple bounds on u
    return h_solver, f, np.ascontiguousarray(A), bupper, blower, None, n, m


def _result(
    z: np.ndarray,
    fval: float,
    exitflag: int,
    info: dict[str, Any],
    factor: np.ndarray | None,
    n: int,
    m: int,
) -> QPResult:
    if exitflag not in (1, 2):
        text = _EXIT_FLAGS.get(exitflag, "unknown exit flag")
        cls = QPInfeasibleError if exitflag == -1 else QPError
        raise cls(
            exitflag,
            f"QP not solved: DAQP exit flag {exitflag} ({text}), "
            f"{info['iterations']} iterations, n = {n}, {n + m} constraints",
        )
    u = factor @ z if factor is not None else np.asarray(z)
    return QPResult(
        u=np.asarray(u, dtype=float),
        objective=float(fval),
        multipliers=np.asarray(info["lam"], dtype=float),
        iterations=int(info["iterations"]),
        solve_time=float(info["solve_time"]),
        setup_time=float(info["setup_time"]),
    )


def solve_qp(
    H: np.ndarray | None,
    f: np.ndarray,
    lower: float | Sequence[float] | np.ndarray | None = None,
    upper: float | Sequence[float] | np.ndarray | None = None,
    A: np.ndarray | None = None,
    a_lower: float | Sequence[float] | np.ndarray | None = None,
    a_upper: float | Sequence[float] | np.ndarray | None = None,
    *,
    hessian_inverse_factor: np.ndarray | None = None,
    dual_start: np.ndarray | None = None,
    iter_limit: int = 1000,
    primal_tol: float = 1e-9,
) -> QPResult:
    """One QP, no workspace kept (see :meth:`QPSolver.solve` for the arguments).  ``dual_start``
    (multipliers of a similar problem, layout of ``QPResult.multipliers``) warm-starts the active
    set; ``primal_tol`` is the constraint tolerance in u's units."""
    h_s, f_s, a_s, bupper, blower, factor, n, m = _prepare(
        H, f, lower, upper, A, a_lower, a_upper, hessian_inverse_factor
    )
    kwargs = {}
    if dual_start is not None:
        ds = np.asarray(dual_start, dtype=float)
        if ds.shape != (n + m,):
            raise ValueError(f"dual_start must have {n + m} entries, got shape {ds.shape}")
        kwargs["dual_start"] = ds
    z, fval, exitflag, info = daqp.solve(
        np.eye(n) if h_s is None else h_s,
        f_s,
        a_s,
        bupper,
        blower,
        np.zeros(n + m, dtype=np.int32),
        iter_limit=iter_limit,
        primal_tol=primal_tol,
        **kwargs,
    )
    return _result(z, fval, exitflag, info, factor, n, m)
