"""The MaxEnt trajectory distribution on a tag lattice, exactly (docs/design.md §4.13).

On a task whose output is one tag per source position (NER), a reward that depends on the
prefix only through the previous tag,

    r_θ(s_t, a_t) = u_θ(t, y_t) + A_θ(y_{t−1}, y_t)      (y_{−1} = a start state),

plus an end reward e_θ(y_{T−1}) for the forced EOS, makes the MaxEnt IRL distribution over
allowed outputs (Ziebart et al. 2008, eqs. 1–4; docs/design.md §4.13)

    p_θ(y) = exp(R_θ(y)) / Z(θ),   R_θ(y) = Σ_t r_θ(s_t, y_t) + e_θ(y_{T−1}),

a linear-chain CRF (Lafferty et al. 2001): Z and the expected feature counts E_{p_θ}[μ]
come from forward–backward over the allowed tags. ``log_partition`` is the forward pass;
its gradient with respect to the potentials is the marginals (``marginals``), so autograd
through ``log_partition − sequence_score`` is the MaxEnt gradient E_{p_θ}[μ] − μ_D
(lecture eqs. 7–8) without a hand-written backward pass. ``soft_values`` is the backward
pass: the soft-optimal policy of r_θ, π(y_t | y_{t−1}) = exp(ψ_t + V_{t+1}(y_t) − V_t(y_{t−1})),
whose trajectory distribution is p_θ; ``viterbi`` is its mode.

Shapes: ``unary`` [B, T, K] (u_θ(t, k)), ``transitions`` [K, K] (A[i, j]: from tag i to j),
``start`` [K] (A from the start state), ``end`` [K]; ``lengths`` [B] (≥ 1; positions at or
after a row's length are padding and ignored); ``allowed`` [B, T, K] bool (the task's action
mask at each position) and ``pair_allowed`` [K, K] bool (allowed transitions, e.g. IOB2's
``I-X`` only after ``B-X`` / ``I-X``) are optional. Every function is pure.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from seqil.errors import SeqilError

#: A disallowed entry's potential: finite, so a forward pass through a tag no path can
#: reach has a defined gradient (0) where −inf would give 0 · nan; any sum with it is far
#: below a real score (rows with no allowed sequence are reported as −inf).
MASKED = -1e9


@dataclass(frozen=True)
class TagLattice:
    """A task's outputs as a tag lattice (``Task.lattice``): one of K tags per source word.

    Attributes:
        tag_ids: the K tags' token ids (the lattice's tag k is token ``tag_ids[k]``).
        start_allowed: [K] bool, the tags allowed first (None: all).
        pair_allowed: [K, K] bool, tag j allowed after tag i (None: all).
    """

    tag_ids: tuple[int, ...]
    start_allowed: torch.Tensor | None = None
    pair_allowed: torch.Tensor | None = None

    def __post_init__(self) -> None:
        k = len(self.tag_ids)
        if k < 1 or len(set(self.tag_ids)) != k:
            raise SeqilError(f"a lattice needs K >= 1 distinct tag ids, got {self.tag_ids}")
        if self.start_allowed is not None and tuple(self.start_allowed.shape) != (k,):
            raise SeqilError(f"start_allowed must be [{k}], got {tuple(self.start_allowed.shape)}")
        if self.pair_allowed is not None and tuple(self.pair_allowed.shape) != (k, k):
            raise SeqilError(
                f"pair_allowed must be [{k}, {k}], got {tuple(self.pair_allowed.shape)}"
            )

    @property
    def size(self) -> int:
        return len(self.tag_ids)

    def index(self, vocab: int) -> torch.Tensor:
        """[vocab] long: each token id's tag index, −1 for a token that is not a tag."""
        out = torch.full((vocab,), -1, dtype=torch.long)
        out[torch.tensor(self.tag_ids)] = torch.arange(self.size)
        return out


def _potentials(
    unary: torch.Tensor,
    transitions: torch.Tensor,
    start: torch.Tensor,
    allowed: torch.Tensor | None,
    pair_allowed: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Masked (unary [B, T, K], transitions [K, K], start [K]): disallowed entries −inf."""
    if unary.dim() != 3:
        raise SeqilError(f"unary potentials must be [B, T, K], got shape {tuple(unary.shape)}")
    k = unary.shape[-1]
    if transitions.shape != (k, k) or start.shape != (k,):
        raise SeqilError(
            f"transitions must be [{k}, {k}] and start [{k}], got {tuple(transitions.shape)} "
            f"and {tuple(start.shape)}"
        )
    if allowed is not None:
        unary = unary.masked_fill(~allowed, MASKED)
    if pair_allowed is not None:
        transitions = transitions.masked_fill(~pair_allowed, MASKED)
    return unary, transitions, start


def _check_lengths(lengths: torch.Tensor, steps: int) -> None:
    if lengths.numel() and (int(lengths.min()) < 1 or int(lengths.max()) > steps):
        raise SeqilError(f"lengths must be in [1, {steps}], got {lengths.tolist()}")


def _forward(
    unary: torch.Tensor,
    transitions: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    lengths: torch.Tensor,
) -> torch.Tensor:
    """log Z of masked potentials; ``transitions`` [K, K], or [B, T, K, K] with step t's
    own copy (row t = 0 unused: the start's potentials are ``start``)."""
    per_step = transitions.dim() == 4
    alpha = start + unary[:, 0]  # [B, K]
    for t in range(1, unary.shape[1]):
        pair = transitions[:, t] if per_step else transitions
        step = torch.logsumexp(alpha.unsqueeze(-1) + pair, dim=1) + unary[:, t]
        alpha = torch.where((t < lengths).unsqueeze(-1), step, alpha)
    return torch.logsumexp(alpha + end, dim=-1)


def log_partition(
    unary: torch.Tensor,
    transitions: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    lengths: torch.Tensor,
    allowed: torch.Tensor | None = None,
    pair_allowed: torch.Tensor | None = None,
) -> torch.Tensor:
    """[B] log Z(θ) = log Σ_y exp R_θ(y) over the allowed tag sequences of each row's length
    (the forward algorithm); −inf for a row with no allowed sequence."""
    unary, transitions, start = _potentials(unary, transitions, start, allowed, pair_allowed)
    _check_lengths(lengths, unary.shape[1])
    total = _forward(unary, transitions, start, end, lengths)
    return total.masked_fill(total < MASKED / 2, float("-inf"))


def sequence_score(
    tags: torch.Tensor,
    unary: torch.Tensor,
    transitions: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    lengths: torch.Tensor,
) -> torch.Tensor:
    """[B] R_θ(y) of the tag sequences ``tags`` [B, T] (entries at or after a row's length
    are ignored): Σ_t u(t, y_t) + A(y_{t−1}, y_t), A from the start at t = 0, plus e(y_last)."""
    steps = unary.shape[1]
    _check_lengths(lengths, steps)
    valid = torch.arange(steps, device=tags.device).unsqueeze(0) < lengths.unsqueeze(-1)
    safe = torch.where(valid, tags, torch.zeros_like(tags))
    score = unary.gather(-1, safe.unsqueeze(-1)).squeeze(-1)  # [B, T]
    pairs = transitions[safe[:, :-1], safe[:, 1:]]  # [B, T - 1]
    score = score + torch.cat([start[safe[:, :1]], pairs], dim=1)
    last = safe.gather(1, (lengths - 1).unsqueeze(-1)).squeeze(-1)
    return (score * valid).sum(dim=1) + end[last]


def marginals(
    unary: torch.Tensor,
    transitions: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    lengths: torch.Tensor,
    allowed: torch.Tensor | None = None,
    pair_allowed: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(p_θ(y_t = k) [B, T, K], p_θ(y_{t−1} = i, y_t = j) [B, T, K, K], row t = 0 zero: the
    start's pairs are the step-0 unary marginals), as ∂ log Z / ∂ potentials — the expected
    count of each potential's feature. Zero at padded steps and on rows with Z = 0."""
    _potentials(unary, transitions, start, None, None)  # the shape checks
    rows, steps, k = unary.shape
    _check_lengths(lengths, steps)
    with torch.enable_grad():
        u = unary.detach().clone().requires_grad_(True)
        # One transition copy per (row, step): its gradient is that step's pair marginal.
        pair = transitions.detach().expand(rows, steps, k, k).clone().requires_grad_(True)
        masked_u = u if allowed is None else u.masked_fill(~allowed, MASKED)
        masked_pair = pair if pair_allowed is None else pair.masked_fill(~pair_allowed, MASKED)
        total = _forward(masked_u, masked_pair, start.detach(), end.detach(), lengths)
        # A row with no allowed sequence has no distribution: it contributes nothing.
        total = total.masked_fill(total < MASKED / 2, 0.0)
        unary_grad, pair_grad = torch.autograd.grad(total.sum(), (u, pair))
    return unary_grad, pair_grad


def viterbi(
    unary: torch.Tensor,
    transitions: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    lengths: torch.Tensor,
    allowed: torch.Tensor | None = None,
    pair_allowed: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(the mode of p_θ, tags [B, T] (0 after a row's length), its R_θ [B]): max-product."""
    unary, transitions, start = _potentials(unary, transitions, start, allowed, pair_allowed)
    rows, steps, k = unary.shape
    _check_lengths(lengths, steps)
    score = start + unary[:, 0]
    back = []
    for t in range(1, steps):
        best, arg = (score.unsqueeze(-1) + transitions).max(dim=1)  # [B, K] over the previous
        live = (t < lengths).unsqueeze(-1)
        score = torch.where(live, best + unary[:, t], score)
        # A padded step points each tag to itself, so the trace passes through unchanged.
        back.append(torch.where(live, arg, torch.arange(k, device=arg.device).expand(rows, k)))
    total, last = (score + end).max(dim=-1)
    tags = [last]
    for arg in reversed(back):
        last = arg.gather(1, last.unsqueeze(-1)).squeeze(-1)
        tags.append(last)
    path = torch.stack(tags[::-1], dim=1)
    valid = torch.arange(steps, device=path.device).unsqueeze(0) < lengths.unsqueeze(-1)
    return torch.where(valid, path, torch.zeros_like(path)), total


def soft_values(
    unary: torch.Tensor,
    transitions: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    lengths: torch.Tensor,
    allowed: torch.Tensor | None = None,
    pair_allowed: torch.Tensor | None = None,
) -> torch.Tensor:
    """[B, T + 1, K] V_t(y_{t−1} = i) = log Σ over the allowed completions from step t of
    exp(their reward), the soft value of the state "at step t after tag i" (the backward
    pass; V at a row's length is the end reward e(i)); log Z = logsumexp_k(start_k + u_0k +
    V_1(k)). The soft-optimal policy is log π(j | t, i) = A(i, j) + u(t, j) + V_{t+1}(j) −
    V_t(i)."""
    unary, transitions, start = _potentials(unary, transitions, start, allowed, pair_allowed)
    rows, steps, k = unary.shape
    _check_lengths(lengths, steps)
    values = [end.expand(rows, k)]  # V at step T for a full-length row
    for t in range(steps - 1, 0, -1):
        inner = torch.logsumexp(transitions + (unary[:, t] + values[-1]).unsqueeze(1), dim=-1)
        at_end = (t == lengths).unsqueeze(-1)
        past = (t > lengths).unsqueeze(-1)
        value = torch.where(at_end, end.expand(rows, k), inner)
        values.append(torch.where(past, end.expand(rows, k), value))
    values = values[::-1]  # V_1 … V_T
    first = torch.zeros(rows, k, dtype=unary.dtype, device=unary.device)
    return torch.stack([first, *values], dim=1)


# ---------------------------------------------------------------------- a linear CRF's θ
def linear_crf_size(state_dim: int, tags: int) -> int:
    """d of θ = [W (K × state_dim, row-major); b (K); A (K × K); start (K); end (K)]."""
    return tags * state_dim + tags + tags * tags + 2 * tags


def linear_crf_terms(
    theta: torch.Tensor, states: torch.Tensor, tags: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(unary [B, T, K], transitions, start, end) of the linear reward r_θ: u(t, k) =
    W_k · h_t + b_k over fixed states h [B, T, state_dim], θ flat as ``linear_crf_size``
    lays it out (differentiable in θ)."""
    dim = states.shape[-1]
    if theta.dim() != 1 or theta.shape[0] != linear_crf_size(dim, tags):
        raise SeqilError(f"θ must be [{linear_crf_size(dim, tags)}] for {tags} tags over "
                         f"{dim}-wide states, got {tuple(theta.shape)}")  # fmt: skip
    w, rest = theta[: tags * dim].reshape(tags, dim), theta[tags * dim :]
    bias, rest = rest[:tags], rest[tags:]
    transitions, rest = rest[: tags * tags].reshape(tags, tags), rest[tags * tags :]
    start, end = rest[:tags], rest[tags:]
    return states @ w.T + bias, transitions, start, end


def linear_crf_nll(
    theta: torch.Tensor,
    states: torch.Tensor,
    tags_seq: torch.Tensor,
    lengths: torch.Tensor,
    tags: int,
    allowed: torch.Tensor | None = None,
    pair_allowed: torch.Tensor | None = None,
) -> torch.Tensor:
    """The mean MaxEnt negative log-likelihood of demonstrations ``tags_seq`` [B, T],
    mean_b [log Z_b(θ) − R_θ(y_b)] (lecture eq. 5), for a linear reward over fixed states."""
    unary, transitions, start, end = linear_crf_terms(theta, states, tags)
    log_z = log_partition(unary, transitions, start, end, lengths, allowed, pair_allowed)
    score = sequence_score(tags_seq, unary, transitions, start, end, lengths)
    return (log_z - score).mean()


def linear_crf_hessian(
    theta: torch.Tensor,
    states: torch.Tensor,
    tags_seq: torch.Tensor,
    lengths: torch.Tensor,
    tags: int,
    allowed: torch.Tensor | None = None,
    pair_allowed: torch.Tensor | None = None,
) -> torch.Tensor:
    """[d, d] the exact Hessian of ``linear_crf_nll`` at θ: R_θ is linear in θ, so it is the
    mean over rows of the covariance of the feature counts μ under p_θ (positive
    semi-definite), by double autograd through the forward algorithm."""
    from torch.func import hessian

    def nll(flat: torch.Tensor) -> torch.Tensor:
        return linear_crf_nll(flat, states, tags_seq, lengths, tags, allowed, pair_allowed)

    return hessian(nll)(theta)
