"""ELIRL's shared basis: the lasso against closed forms and an independent solver, L against
a direct minimisation of its objective, and reverse transfer."""

from __future__ import annotations

import pytest
import torch

from seqil.algorithms.multitask.elirl_basis import (
    Basis,
    add_task,
    encode,
    objective,
    reconstruction_error,
    reverse_transfer,
    solve_basis,
    whitening,
)
from seqil.errors import SeqilError


def _spd(d: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    m = torch.randn(d, d, generator=generator, dtype=torch.float64)
    return m @ m.T + 0.5 * torch.eye(d, dtype=torch.float64)


def _soft(x: torch.Tensor, t: float) -> torch.Tensor:
    return torch.sign(x) * torch.clamp(x.abs() - t, min=0)


def ista(theta, hessian, basis, mu, steps=20000):
    """Proximal gradient on μ‖s‖₁ + (θ − Ls)ᵀ H (θ − Ls): an independent lasso solver."""
    gram = basis.T @ hessian @ basis
    step = 1.0 / (2 * torch.linalg.eigvalsh(gram).max())
    s = torch.zeros(basis.shape[1], dtype=torch.float64)
    for _ in range(steps):
        grad = -2 * basis.T @ hessian @ (theta - basis @ s)
        s = _soft(s - step * grad, step * mu)
    return s


def test_whitening_gives_the_h_norm():
    hessian = _spd(4, 0)
    x = torch.randn(4, dtype=torch.float64)
    whiten = whitening(hessian)
    assert float((whiten @ x).square().sum()) == pytest.approx(float(x @ hessian @ x), rel=1e-6)


@pytest.mark.parametrize("mu", [0.0, 0.3, 2.0])
def test_lasso_is_soft_thresholding_on_an_orthogonal_design(mu):
    # H = I and orthonormal columns: s_j = soft(l_jᵀ θ, μ / 2) exactly.
    q, _ = torch.linalg.qr(torch.randn(6, 3, generator=torch.Generator().manual_seed(1),
                                       dtype=torch.float64))  # fmt: skip
    theta = torch.randn(6, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    expected = _soft(q.T @ theta, mu / 2)
    code = encode(theta, torch.eye(6, dtype=torch.float64), q, mu)
    assert torch.allclose(code, expected, atol=1e-7)
    # The same through a non-identity H: L = R^{-T} Q makes the whitened design Q.
    hessian = _spd(6, 3)
    whiten = whitening(hessian)
    basis = torch.linalg.solve(whiten, q)
    code = encode(theta, hessian, basis, mu)
    assert torch.allclose(code, _soft(q.T @ (whiten @ theta), mu / 2), atol=1e-6)


def test_lasso_matches_an_independent_solver_on_a_general_design():
    generator = torch.Generator().manual_seed(4)
    basis = torch.randn(5, 3, generator=generator, dtype=torch.float64)
    theta = torch.randn(5, generator=generator, dtype=torch.float64)
    hessian = _spd(5, 5)
    code = encode(theta, hessian, basis, 0.5)
    reference = ista(theta, hessian, basis, 0.5)
    assert objective(theta, hessian, basis, code, 0.5) == pytest.approx(
        objective(theta, hessian, basis, reference, 0.5), rel=1e-6
    )
    assert torch.allclose(code, reference, atol=1e-4)


def test_two_task_toy_matches_the_closed_form_and_a_direct_minimisation():
    d, k, mu, lam = 3, 2, 0.05, 0.01
    thetas = [torch.tensor([1.0, 0.5, -0.2], dtype=torch.float64),
              torch.tensor([-0.3, 1.2, 0.8], dtype=torch.float64)]  # fmt: skip
    hessians = [_spd(3, 6), _spd(3, 7)]
    state = Basis.empty(d, k, mu, lam)
    state = add_task(state, "one", thetas[0], hessians[0])
    assert torch.equal(state.basis[:, 0], thetas[0])  # the first k tasks are L's columns
    assert float(state.tasks[0].code[1]) == 0.0  # the empty column is not used
    state = add_task(state, "two", thetas[1], hessians[1])
    # s^(2) against L = [θ1, θ2] (its value before L is re-solved).
    initial = torch.stack(thetas, dim=1)
    assert torch.allclose(state.tasks[1].code, ista(thetas[1], hessians[1], initial, mu),
                          atol=1e-4)  # fmt: skip
    # A and b by their definitions, and L as the minimiser of the objective with s fixed.
    codes = [t.code for t in state.tasks]
    a = sum(torch.kron(torch.outer(s, s), h) for s, h in zip(codes, hessians, strict=True))
    b = sum(torch.kron(s, h @ t) for s, h, t in zip(codes, hessians, thetas, strict=True))
    assert torch.allclose(state.a, a) and torch.allclose(state.b, b)
    assert torch.allclose(state.basis, solve_basis(a, b, 2, lam, d))
    basis = torch.zeros(d, k, dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.LBFGS(
        [basis], max_iter=500, tolerance_grad=1e-12, tolerance_change=1e-14,
        line_search_fn="strong_wolfe",
    )  # fmt: skip

    def loss():
        optimizer.zero_grad()
        value = (
            sum(
                (t - basis @ s) @ h @ (t - basis @ s)
                for s, h, t in zip(codes, hessians, thetas, strict=True)
            )
            / 2
        )
        value = value + lam * basis.square().sum()
        value.backward()
        return value

    optimizer.step(loss)
    assert torch.allclose(state.basis, basis.detach(), atol=1e-6)


def test_reverse_transfer_never_raises_a_tasks_objective():
    d, k = 4, 2
    state = Basis.empty(d, k, mu=0.1, lam=0.01)
    generator = torch.Generator().manual_seed(8)
    for t in range(5):
        state = add_task(state, f"t{t}", torch.randn(d, generator=generator, dtype=torch.float64),
                         _spd(d, 10 + t))  # fmt: skip
    after = reverse_transfer(state)
    for old, new in zip(state.tasks, after.tasks, strict=True):
        before = objective(old.theta, old.hessian, state.basis, old.code, state.mu)
        assert objective(new.theta, new.hessian, after.basis, new.code, after.mu) <= before + 1e-9
    # Without the sparsity term the re-encoding is least squares: the error itself cannot rise.
    plain = Basis(state.basis, state.a, state.b, state.tasks, 0.0, state.lam)
    again = reverse_transfer(plain)
    for old, new in zip(plain.tasks, again.tasks, strict=True):
        assert reconstruction_error(new.theta, new.hessian, again.basis, new.code) <= (
            reconstruction_error(old.theta, old.hessian, plain.basis, old.code) + 1e-9
        )


def test_shapes_are_checked():
    with pytest.raises(SeqilError, match="square"):
        add_task(Basis.empty(3, 2), "x", torch.zeros(3), torch.zeros(3, 2))
    with pytest.raises(SeqilError, match="rows"):
        add_task(Basis.empty(3, 2), "x", torch.zeros(4), torch.eye(4))
