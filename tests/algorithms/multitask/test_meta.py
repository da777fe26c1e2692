"""The meta-learners' updates against their formulas: Reptile's step, FOMAML's gradient at
the adapted weights, MAML's gradient against finite differences; and k = 0 adaptation."""

from __future__ import annotations

import copy

import pytest
import torch
from torch.func import functional_call

from seqil.algorithms.multitask.meta import (
    bc_loss,
    first_order_gradient,
    inner_adapt,
    maml_gradient,
    named_params,
    reptile_update,
    second_order_context,
)

ALPHA = 0.3


class Toy(torch.nn.Module):
    """A two-layer tanh network: curved enough that MAML's second-order term is not zero."""

    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Linear(3, 4)
        self.b = torch.nn.Linear(4, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.b(torch.tanh(self.a(x)))


def _toy(seed: int = 0) -> Toy:
    torch.manual_seed(seed)
    return Toy().double()


def _data(seed: int, n: int = 5) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {"x": torch.randn(n, 3, generator=generator, dtype=torch.float64),
            "y": torch.randn(n, 2, generator=generator, dtype=torch.float64)}  # fmt: skip


def _loss(model: torch.nn.Module):
    def loss(params, batch):
        out = functional_call(model, params, (batch["x"],))
        return ((out - batch["y"]) ** 2).mean()

    return loss


def _sgd_by_hand(model: torch.nn.Module, batches, lr: float) -> dict[str, torch.Tensor]:
    """Plain torch.optim.SGD on a copy: the independent reference for the inner loop."""
    twin = copy.deepcopy(model)
    optimizer = torch.optim.SGD(twin.parameters(), lr=lr)
    for batch in batches:
        optimizer.zero_grad()
        ((twin(batch["x"]) - batch["y"]) ** 2).mean().backward()
        optimizer.step()
    return {n: p.detach().clone() for n, p in twin.named_parameters()}


def test_inner_adapt_is_sgd() -> None:
    model = _toy()
    batches = [_data(1), _data(2), _data(3)]
    adapted = inner_adapt(named_params(model), _loss(model), batches, ALPHA, second_order=False)
    for name, value in _sgd_by_hand(model, batches, ALPHA).items():
        assert torch.allclose(adapted[name], value, atol=1e-12), name


def test_reptile_update_is_the_formula() -> None:
    model = _toy()
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    tasks = [[_data(1), _data(2)], [_data(3), _data(4)], [_data(5), _data(6)]]
    adapted = [_sgd_by_hand(model, batches, ALPHA) for batches in tasks]
    epsilon = 0.25
    reptile_update(model, adapted, epsilon)
    for name, p in model.named_parameters():
        mean = sum(a[name] for a in adapted) / 3
        expected = before[name] + epsilon * (mean - before[name])
        assert torch.allclose(p, expected, atol=1e-12), name
    # ε = 1 with one task lands exactly on that task's adapted weights.
    reptile_update(model, [adapted[0]], 1.0)
    assert all(torch.allclose(p, adapted[0][n]) for n, p in model.named_parameters())


def test_fomaml_gradient_is_the_query_gradient_at_the_adapted_weights() -> None:
    model = _toy()
    support, query = [_data(1), _data(1)], _data(2)
    loss = _loss(model)
    start = {n: p.detach().clone().requires_grad_(True) for n, p in named_params(model).items()}
    adapted = inner_adapt(start, loss, support, ALPHA, second_order=False)
    grads = first_order_gradient(adapted, loss(adapted, query))
    twin = copy.deepcopy(model)
    by_hand = _sgd_by_hand(model, support, ALPHA)
    with torch.no_grad():
        for name, p in twin.named_parameters():
            p.copy_(by_hand[name])
    ((twin(query["x"]) - query["y"]) ** 2).mean().backward()
    for name, p in twin.named_parameters():
        assert torch.allclose(grads[name], p.grad, atol=1e-12), name


def _meta_objective(model, loss, support, query, flat_direction=None, step=0.0):
    """L_query(θ'(θ + step·d)) for the finite differences."""
    params = named_params(model)
    moved, offset = {}, 0
    for name, p in params.items():
        n = p.numel()
        delta = 0.0 if flat_direction is None else flat_direction[offset : offset + n].view_as(p)
        moved[name] = (p.detach() + step * delta).requires_grad_(True)
        offset += n
    adapted = inner_adapt(moved, loss, support, ALPHA, second_order=False)
    return float(loss(adapted, query).detach())


@pytest.mark.parametrize("seed", [0, 1])
def test_maml_gradient_matches_finite_differences_on_a_toy(seed: int) -> None:
    model = _toy(seed)
    loss = _loss(model)
    support, query = [_data(10 + seed), _data(20 + seed)], _data(30 + seed)
    params = named_params(model)
    adapted = inner_adapt(params, loss, support, ALPHA, second_order=True)
    grads = maml_gradient(params, adapted, loss(adapted, query))
    flat = torch.cat([grads[n].reshape(-1) for n in params])
    generator = torch.Generator().manual_seed(seed)
    for _ in range(3):
        d = torch.randn(flat.numel(), generator=generator, dtype=torch.float64)
        h = 1e-5
        numeric = (
            _meta_objective(model, loss, support, query, d, h)
            - _meta_objective(model, loss, support, query, d, -h)
        ) / (2 * h)
        assert float(flat @ d) == pytest.approx(numeric, rel=1e-6, abs=1e-9)
    # The first-order gradient differs: the second-order term is really there.
    start = {n: p.detach().clone().requires_grad_(True) for n, p in params.items()}
    first = inner_adapt(start, loss, support, ALPHA, second_order=False)
    fo = first_order_gradient(first, loss(first, query))
    assert not torch.allclose(flat, torch.cat([fo[n].reshape(-1) for n in params]), atol=1e-6)


def test_maml_gradient_matches_finite_differences_on_a_tiny_t5() -> None:
    """The same check through the real policy and BC loss (float64, no dropout). T5's layer
    norm takes its variance in float32 whatever the dtype, so differences under ~1e-4 are
    rounding: the step is 1e-4, and a smooth feed-forward (gated GELU; ReLU's kinks add
    their own error at that step) keeps the truncation error below the tolerance."""
    from seqil.models import build_default_model

    torch.manual_seed(0)
    tiny = dict(d_model=8, d_ff=8, num_layers=1, num_heads=2, d_kv=4, dropout_rate=0.0)
    model = build_default_model(12, feed_forward_proj="gated-gelu", **tiny).double()
    loss = bc_loss(model)

    def batch(seed):
        g = torch.Generator().manual_seed(seed)
        ids = torch.randint(3, 12, (3, 4), generator=g)
        labels = torch.cat([torch.randint(3, 12, (3, 3), generator=g),
                            torch.ones(3, 1, dtype=torch.long)], dim=1)  # fmt: skip
        return {"input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": labels}

    support, query = [batch(1), batch(2)], batch(3)
    params = named_params(model)
    with second_order_context():  # the fused attention kernels have no double backward
        adapted = inner_adapt(params, loss, support, ALPHA, second_order=True)
        grads = maml_gradient(params, adapted, loss(adapted, query))
    flat = torch.cat([grads[n].reshape(-1) for n in params])
    d = torch.randn(flat.numel(), generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    h = 1e-4
    numeric = (
        _meta_objective(model, loss, support, query, d, h)
        - _meta_objective(model, loss, support, query, d, -h)
    ) / (2 * h)
    assert float(flat @ d) == pytest.approx(numeric, rel=2e-4)
    start = {n: p.detach().clone().requires_grad_(True) for n, p in params.items()}
    first = inner_adapt(start, loss, support, ALPHA, second_order=False)
    fo = first_order_gradient(first, loss(first, query))
    fo_flat = torch.cat([fo[n].reshape(-1) for n in params])
    assert float(fo_flat @ d) != pytest.approx(numeric, rel=2e-3)  # FOMAML would fail it


@pytest.mark.parametrize(
    ("algo", "inner", "passes"),
    [("maml", "bc", 2 * 2 * 3), ("fomaml", "dagger", 2 * 2 * 3), ("reptile", "dagger", 2 * 2 * 2)],
)
def test_meta_learners_train_from_the_cli(algo: str, inner: str, passes: int, tmp_path) -> None:
    """Two outer steps of two tasks, two inner steps: the run folder, its per-task dev
    metrics and the gradient passes it counts."""
    import json

    from seqil.cli.main import main

    from .conftest import SMOKE

    out = tmp_path / algo
    assert main(["train", "--algo", algo, "--family", SMOKE, "--max-steps", "2",
                 "--meta-batch", "2", "--inner-steps", "2", "--support-size", "4",
                 "--query-size", "4", "--inner-learner", inner, "--d-model", "32",
                 "--max-eval-examples", "4", "--output-dir", str(out)]) == 0  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["outer_steps"] == 2 and metrics["gradient_passes"] == passes
    assert metrics["train_steps"] == passes and "descramble_pydoc/token_kendall_tau" in metrics
