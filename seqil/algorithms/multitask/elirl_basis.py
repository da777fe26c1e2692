"""The shared basis of lifelong IRL (ELIRL, Mendez, Shivkumar & Eaton 2018, eqs. 4–6; the
survey seed; docs/design.md §4.17): each task's reward parameters θ^(t) ≈ L s^(t), L ∈ R^{d×k}
shared by every task and s^(t) sparse.

After task t's own fit gives θ^(t) and the Hessian H^(t) of its negative log-likelihood:

- **encode** — s^(t) = argmin_s μ‖s‖₁ + ‖θ^(t) − L s‖²_{H^(t)}, a lasso: with the Cholesky
  factor H = R Rᵀ it is ‖Rᵀθ − RᵀL s‖² + μ‖s‖₁, solved by scikit-learn's ``Lasso`` on that
  whitened design (its objective is (1/2n)‖y − Xw‖² + α‖w‖₁ with n = d rows, so α = μ / 2d);
- **update** — A ← A + (s sᵀ) ⊗ H, b ← b + s ⊗ (H θ) (column-major vec), and
  L = mat((A/T + λI)⁻¹ b/T): the minimiser of (1/T) Σ_t ‖θ^(t) − L s^(t)‖²_{H^(t)} + λ‖L‖²_F;
- **initialisation** — the first k tasks' θ are L's columns (L is re-solved from A and b only
  once T ≥ k: before, A has rank < dk and the minimiser would be pulled to 0 by λ alone);
- **reverse transfer** — re-encode every earlier task against the current L (each s^(t)'s
  lasso objective cannot rise: the old s^(t) is feasible), then rebuild A and b.

Pure functions on float64 tensors; the learner that fits θ^(t), H^(t) per task lives beside.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from seqil.errors import SeqilError

#: Added to a Hessian's diagonal before its Cholesky factorisation: a MaxEnt Hessian (the
#: feature-count covariance) is only positive SEMI-definite — features that never vary
#: (a tag a task never uses) give zero rows.
JITTER = 1e-8


def whitening(hessian: torch.Tensor) -> torch.Tensor:
    """Rᵀ [d, d] with RᵀR = H + εI (R the lower Cholesky factor): ‖x‖²_H = ‖Rᵀx‖²."""
    hessian = _square(hessian, "hessian").double()
    eye = torch.eye(hessian.shape[0], dtype=torch.float64)
    sym = (hessian + hessian.T) / 2 + JITTER * eye
    factor, info = torch.linalg.cholesky_ex(sym)
    if int(info):
        raise SeqilError("the Hessian is not positive semi-definite (Cholesky failed)")
    return factor.T


def h_norm_squared(x: torch.Tensor, hessian: torch.Tensor) -> float:
    """‖x‖²_H = xᵀ H x."""
    x = x.double()
    return float(x @ hessian.double() @ x)


def encode(
    theta: torch.Tensor, hessian: torch.Tensor, basis: torch.Tensor, mu: float
) -> torch.Tensor:
    """[k] s = argmin_s μ‖s‖₁ + ‖θ − L s‖²_H (ELIRL eq. 5), by scikit-learn's coordinate
    descent on the whitened problem.

    Args:
        theta: [d] the task's reward parameters.
        hessian: [d, d] the Hessian of its negative log-likelihood at θ.
        basis: [d, k] L.
        mu: the sparsity weight μ >= 0 (0: least squares in the H-norm).
    """
    import numpy as np
    from sklearn.linear_model import Lasso

    d, k = _basis(basis, theta)
    if mu < 0:
        raise SeqilError(f"mu must be >= 0, got {mu}")
    whiten = whitening(hessian)
    design = (whiten @ basis.double()).numpy()
    target = (whiten @ theta.double()).numpy()
    if mu == 0:
        solution = np.linalg.lstsq(design, target, rcond=None)[0]
    else:
        lasso = Lasso(alpha=mu / (2 * d), fit_intercept=False, max_iter=100_000, tol=1e-12)
        solution = lasso.fit(design, target).coef_
    return torch.as_tensor(np.asarray(solution, dtype=np.float64).reshape(k))


def objective(
    theta: torch.Tensor, hessian: torch.Tensor, basis: torch.Tensor, code: torch.Tensor, mu: float
) -> float:
    """μ‖s‖₁ + ‖θ − L s‖²_H: what ``encode`` minimises."""
    return mu * float(code.double().abs().sum()) + reconstruction_error(theta, hessian, basis, code)


def reconstruction_error(
    theta: torch.Tensor, hessian: torch.Tensor, basis: torch.Tensor, code: torch.Tensor
) -> float:
    """‖θ − L s‖²_H."""
    return h_norm_squared(theta.double() - basis.double() @ code.double(), hessian)


@dataclass(frozen=True)
class TaskRecord:
    """One task seen: its θ^(t), H^(t) and current code s^(t)."""

    name: str
    theta: torch.Tensor
    hessian: torch.Tensor
    code: torch.Tensor

    def __post_init__(self) -> None:
        d = self.theta.shape[0]
        if self.theta.dim() != 1 or tuple(self.hessian.shape) != (d, d):
            shapes = f"{tuple(self.theta.shape)} and {tuple(self.hessian.shape)}"
            raise SeqilError(f"task {self.name!r}: θ [d] and H [d, d] expected, got {shapes}")


@dataclass(frozen=True)
class Basis:
    """The state of the shared basis after T tasks: L [d, k], A [dk, dk], b [dk].

    Attributes:
        basis: L.
        a: Σ_t (s sᵀ) ⊗ H.
        b: Σ_t s ⊗ (H θ).
        tasks: the tasks seen, in order.
        mu: the lasso's sparsity weight.
        lam: the ridge weight λ on L.
    """

    basis: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    tasks: tuple[TaskRecord, ...] = field(default_factory=tuple)
    mu: float = 0.1
    lam: float = 1e-3

    def __post_init__(self) -> None:
        d, k = self.basis.shape
        if tuple(self.a.shape) != (d * k, d * k) or tuple(self.b.shape) != (d * k,):
            raise SeqilError(f"A must be [{d * k}, {d * k}] and b [{d * k}] for L [{d}, {k}]")
        if self.mu < 0 or self.lam <= 0:
            raise SeqilError(f"mu must be >= 0 and lam > 0, got {self.mu} and {self.lam}")

    @property
    def k(self) -> int:
        return int(self.basis.shape[1])

    @classmethod
    def empty(cls, d: int, k: int, mu: float = 0.1, lam: float = 1e-3) -> Basis:
        zeros = torch.zeros
        return cls(zeros(d, k, dtype=torch.float64), zeros(d * k, d * k, dtype=torch.float64),
                   zeros(d * k, dtype=torch.float64), (), mu, lam)  # fmt: skip


def accumulate(
    a: torch.Tensor, b: torch.Tensor, theta: torch.Tensor, hessian: torch.Tensor,
    code: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """A + (s sᵀ) ⊗ H and b + s ⊗ (H θ) (ELIRL eq. 6; vec is column-major: L's columns
    stacked)."""
    code, hessian, theta = code.double(), hessian.double(), theta.double()
    return a + torch.kron(torch.outer(code, code), hessian), b + torch.kron(code, hessian @ theta)


def solve_basis(a: torch.Tensor, b: torch.Tensor, tasks: int, lam: float, d: int) -> torch.Tensor:
    """L [d, k] = mat((A/T + λI)⁻¹ b/T): the minimiser of (1/T) Σ_t ‖θ_t − L s_t‖²_{H_t} +
    λ‖L‖²_F."""
    if tasks < 1:
        raise SeqilError("no task to solve the basis from")
    size = a.shape[0]
    eye = torch.eye(size, dtype=torch.float64)
    vec = torch.linalg.solve(a / tasks + lam * eye, b / tasks)
    return vec.reshape(size // d, d).T  # column-major: column j is vec[j d : (j + 1) d]


def add_task(state: Basis, name: str, theta: torch.Tensor, hessian: torch.Tensor) -> Basis:
    """Task T + 1 seen: (while T < k) θ becomes L's next column; s encoded against L; A, b
    updated; L re-solved once T + 1 >= k."""
    d, k = state.basis.shape
    theta, hessian = theta.double(), _square(hessian, "hessian").double()
    if theta.shape != (d,):
        raise SeqilError(f"task {name!r}: θ has {tuple(theta.shape)}, the basis {d} rows")
    basis = state.basis.clone()
    seen = len(state.tasks)
    if seen < k:
        basis[:, seen] = theta
    code = encode(theta, hessian, basis, state.mu)
    a, b = accumulate(state.a, state.b, theta, hessian, code)
    tasks = (*state.tasks, TaskRecord(name, theta, hessian, code))
    if len(tasks) >= k:
        basis = solve_basis(a, b, len(tasks), state.lam, d)
    return Basis(basis, a, b, tasks, state.mu, state.lam)


def reverse_transfer(state: Basis) -> Basis:
    """Every task re-encoded against the current L, and A, b rebuilt from the new codes
    (L itself is kept: the next task's update re-solves it)."""
    d, k = state.basis.shape
    a = torch.zeros(d * k, d * k, dtype=torch.float64)
    b = torch.zeros(d * k, dtype=torch.float64)
    tasks = []
    for task in state.tasks:
        code = encode(task.theta, task.hessian, state.basis, state.mu)
        a, b = accumulate(a, b, task.theta, task.hessian, code)
        tasks.append(TaskRecord(task.name, task.theta, task.hessian, code))
    return Basis(state.basis, a, b, tuple(tasks), state.mu, state.lam)


def reconstructed(state: Basis, index: int) -> torch.Tensor:
    """[d] L s^(t) of task ``index``: the reward parameters the basis gives it."""
    return state.basis @ state.tasks[index].code


def _square(matrix: torch.Tensor, what: str) -> torch.Tensor:
    if matrix.dim() != 2 or matrix.shape[0] != matrix.shape[1]:
        raise SeqilError(f"{what} must be square [d, d], got {tuple(matrix.shape)}")
    return matrix


def _basis(basis: torch.Tensor, theta: torch.Tensor) -> tuple[int, int]:
    if basis.dim() != 2 or theta.dim() != 1 or basis.shape[0] != theta.shape[0]:
        raise SeqilError(f"L [d, k] and θ [d] expected, got {tuple(basis.shape)} and "
                         f"{tuple(theta.shape)}")  # fmt: skip
    return int(basis.shape[0]), int(basis.shape[1])
