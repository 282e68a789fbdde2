"""The task-space inverse-dynamics QP of the whole-body controller.

Decision variables ``x = [q̈ (nv), f (3·n_c)]``: generalized accelerations
(MuJoCo's free-joint convention: root linear acceleration in the world frame,
root angular acceleration in the pelvis frame, then the joints) and one
world-frame force per contact point. Joint torques are not variables: the
actuated rows of the equations of motion give them as an affine function of
``x``,

    τ = M_a q̈ + h_a − J_aᵀ f          (M q̈ + h = Sᵀ τ + J_cᵀ f, h = bias − passive)

so the problem is

    minimize    Σ_k w_k ‖A_k x − b_k‖² + regularization
    subject to  M_u q̈ + h_u = J_uᵀ f                      (floating-base rows: 6 equalities)
                J_foot q̈ + J̇_foot q̇ = a_foot,des           (feet in contact: 6 equalities each)
                −τ_max ≤ M_a q̈ + h_a − J_aᵀ f ≤ τ_max      (torque limits)
                f_z ≥ 0, |f_x|, |f_y| ≤ μ / √2 · f_z         (unilateral, friction pyramid inside the cone)

Everything here is plain dense linear algebra on numpy arrays; the caller
(:mod:`omg_core.sim.wbc.tracker`) fills in MuJoCo's quantities. The QP is
handed to a solver through ``qpsolvers`` (``daqp`` by default, see
``docs/physics.md`` for why).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from omg_core.errors import ConfigError

__all__ = ["QPProblem", "QPSolution", "TaskSet", "solve_qp", "skew", "SOLVERS"]

SOLVERS = ("daqp", "proxqp", "osqp")


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass
class TaskSet:
    """Accumulates weighted least-squares tasks ``w ‖A x − b‖²`` into ``½ xᵀ P x + qᵀ x``."""

    size: int
    record: bool = False  # keep every task (name, A, b, weights) for diagnostics
    P: np.ndarray = field(init=False)
    q: np.ndarray = field(init=False)
    terms: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.P = np.zeros((self.size, self.size))
        self.q = np.zeros(self.size)

    def residuals(self, x: np.ndarray) -> dict[str, float]:
        """Weighted squared residual of every recorded task at ``x``, summed per name."""
        out: dict[str, float] = {}
        for name, A, b, weight in self.terms:
            out[name] = out.get(name, 0.0) + float(weight @ (A @ x - b) ** 2)
        return out

    def add(self, A: np.ndarray, b: np.ndarray, weight: float | np.ndarray, name: str = "") -> None:
        """Add ``Σ_i weight_i (A_i x − b_i)²`` (row weights broadcast)."""
        weight = np.broadcast_to(np.asarray(weight, dtype=np.float64), b.shape)
        if self.record:
            self.terms.append((name, A.copy(), b.copy(), weight.copy()))
        weighted = A * weight[:, None]
        self.P += 2.0 * A.T @ weighted
        self.q -= 2.0 * weighted.T @ b

    def add_rows(self, columns: np.ndarray, b: np.ndarray, weight: float | np.ndarray, name: str = "") -> None:
        """A task on single variables: ``Σ_i w_i (x[columns_i] − b_i)²`` (no dense A needed)."""
        weight = np.broadcast_to(np.asarray(weight, dtype=np.float64), b.shape)
        if self.record:
            A = np.zeros((len(b), self.size))
            A[np.arange(len(b)), columns] = 1.0
            self.terms.append((name, A, b.copy(), weight.copy()))
        self.P[columns, columns] += 2.0 * weight
        self.q[columns] -= 2.0 * weight * b


@dataclass
class QPProblem:
    """``min ½ xᵀ P x + qᵀ x  s.t.  A x = b,  G x ≤ h``; rows of G/A are documented by the builder."""

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    b: np.ndarray
    G: np.ndarray
    h: np.ndarray

    @property
    def size(self) -> int:
        return int(self.q.shape[0])


@dataclass
class QPSolution:
    x: np.ndarray | None
    found: bool
    solve_time_s: float
    solver: str

    @property
    def ok(self) -> bool:
        return self.found and self.x is not None and bool(np.isfinite(self.x).all())


def solve_qp(problem: QPProblem, solver: str = "daqp") -> QPSolution:
    """Solve with ``qpsolvers`` (``solver`` in :data:`SOLVERS`); never raises on an infeasible problem."""
    import qpsolvers

    if solver not in SOLVERS:
        raise ConfigError(f"unknown QP solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    if solver not in qpsolvers.available_solvers:
        raise ConfigError(
            f"QP solver {solver!r} is not installed (available: {', '.join(qpsolvers.available_solvers) or 'none'}); "
            f"pip install qpsolvers[{solver}]"
        )
    qp = qpsolvers.Problem(problem.P, problem.q, problem.G, problem.h, problem.A, problem.b)
    begin = time.perf_counter()
    try:
        if solver == "osqp":
            solution = qpsolvers.solve_problem(qp, solver="osqp", eps_abs=1e-6, eps_rel=1e-6, max_iter=20000)
        else:
            solution = qpsolvers.solve_problem(qp, solver=solver)
    except (ValueError, ArithmeticError, qpsolvers.SolverError):  # numerical trouble: report "not found"
        return QPSolution(None, False, time.perf_counter() - begin, solver)
    elapsed = time.perf_counter() - begin
    x = None if solution.x is None else np.asarray(solution.x, dtype=np.float64)
    return QPSolution(x, bool(solution.found), elapsed, solver)
