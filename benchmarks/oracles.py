"""Benchmark: batched oracle labelling against plain Python and against one greedy decode.

    python benchmarks/oracles.py [--batch 64] [--length 64] [--vocab 1000] [--repeats 7]
                                 [--oracles edit_distance,kendall_tau,rouge_l,hamming]
                                 [--from-scratch] [--no-decode]

Data (seeded): B references of L random tokens, and B roll-ins of L tokens that copy the
reference with 30 % of the positions replaced by random tokens (a learner's roll-in is
usually close to, but not, the reference; the dynamic programs cost the same either way).

Comparisons, all measured in this one run (docs/design.md §9: absolute times on shared CPUs
drift, ratios are what to read):

1. ``Oracle.label`` on the whole batch (all B·(L+1) states) vs the same dynamic program in
   plain Python, example by example and position by position (``Oracle.label_python``:
   incremental rows, O(M) per state). ``--from-scratch`` adds the per-example API called
   once per state (``state_costs(prefix[:t])``, recomputing the row each time).
   "label" is the median of back-to-back calls; "cold" the median of calls made right
   after a Python run, which pay page faults for the memory glibc handed back to the OS.
2. ``Oracle.label`` vs one greedy decode of B sources × L tokens with the default tiny T5
   from ``seqil.models.build_default_model`` (the same config spelled out if that module is
   missing): ``model.generate(do_sample=False, max_new_tokens=L, min_new_tokens=L)``.

Targets: label ≥ 20× faster than Python, and ≤ 10 % of the decode.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from seqil.oracles import Oracle, OracleLabels, get_oracle  # noqa: E402

PAD_ID, EOS_ID = 0, 1


def make_batch(
    batch: int, length: int, vocab: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(references [B, L], roll-ins [B, L], sources [B, L]); token ids in [2, vocab)."""
    generator = torch.Generator().manual_seed(seed)
    references = torch.randint(2, vocab, (batch, length), generator=generator)
    noise = torch.randint(2, vocab, (batch, length), generator=generator)
    replace = torch.rand(batch, length, generator=generator) < 0.3
    rollins = torch.where(replace, noise, references)
    sources = torch.randint(2, vocab, (batch, length), generator=generator)
    return references, rollins, sources


def _calls(fn: Callable[[], object], calls: int) -> list[float]:
    """Wall time of each of ``calls`` consecutive calls, in seconds.

    Each result stays alive until the next one exists, as in a training loop that holds a
    batch's labels while it trains on them.
    """
    times = []
    held = None
    for _ in range(calls):
        start = time.perf_counter()
        held = fn()
        times.append(time.perf_counter() - start)
    del held
    return times


def timed(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time in seconds over ``repeats`` calls after one warm-up."""
    fn()
    return statistics.median(_calls(fn, max(repeats, 1)))


def side_by_side(
    fast: Callable[[], object], slow: Callable[[], object], repeats: int
) -> tuple[float, float, float]:
    """(warm ``fast``, cold ``fast``, ``slow``): median seconds per call.

    Warm: back-to-back calls (steady-state labelling). Cold: the first call right after
    ``slow``, alternating so that drift hits both alike; it is slower because glibc has
    handed the memory ``slow`` freed back to the OS, so fresh tensors pay page faults.
    """
    warm = timed(fast, 3 * repeats)
    cold_times, slow_times = [], []
    for _ in range(max(repeats, 1)):
        slow_times.extend(_calls(slow, 1))
        cold_times.extend(_calls(fast, 1))
    return warm, statistics.median(cold_times), statistics.median(slow_times)


def check_agreement(oracle: Oracle, labels: OracleLabels, rollins: list, refs: list) -> None:
    """The two timed implementations must compute the same Q* (first rows only, for speed)."""
    for b in range(min(4, len(rollins))):
        for t, state in enumerate(oracle.label_python(rollins[b], refs[b])):
            for k, token in enumerate(refs[b]):
                assert abs(labels.ref_costs[b, t, k].item() - state.ref[token]) < 1e-9
            assert abs(labels.other_cost[b, t].item() - state.other) < 1e-9
            assert abs(labels.eos_cost[b, t].item() - state.eos) < 1e-9


def build_model(vocab: int) -> torch.nn.Module:
    try:
        from seqil.models import build_default_model
    except ImportError:  # seqil.models not there yet: the same tiny T5, spelled out
        from transformers import T5Config, T5ForConditionalGeneration

        config = T5Config(
            vocab_size=vocab,
            d_model=64,
            d_ff=128,
            num_layers=2,
            num_decoder_layers=2,
            num_heads=4,
            d_kv=16,
            decoder_start_token_id=PAD_ID,
            pad_token_id=PAD_ID,
            eos_token_id=EOS_ID,
        )
        return T5ForConditionalGeneration(config).eval()
    return build_default_model(vocab, pad_id=PAD_ID, eos_id=EOS_ID).eval()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--length", type=int, default=64)
    parser.add_argument("--vocab", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--oracles", default="edit_distance,kendall_tau,rouge_l,hamming")
    parser.add_argument("--from-scratch", action="store_true")
    parser.add_argument("--no-decode", action="store_true")
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    references, rollins, sources = make_batch(args.batch, args.length, args.vocab, args.seed)
    lengths = torch.full((args.batch,), args.length)
    ref_rows, rollin_rows = references.tolist(), rollins.tolist()
    print(
        f"batch {args.batch} × length {args.length}, vocab {args.vocab}, "
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
        f"medians of {args.repeats} python runs, {3 * args.repeats} warm label calls"
    )

    decode_s = None
    if not args.no_decode:
        model = build_model(args.vocab)
        attention = torch.ones_like(sources)

        def decode() -> None:
            with torch.no_grad():
                model.generate(
                    input_ids=sources,
                    attention_mask=attention,
                    do_sample=False,
                    num_beams=1,
                    max_new_tokens=args.length,
                    min_new_tokens=args.length,
                )

        decode_s = timed(decode, 3)

    rows = []
    for name in args.oracles.split(","):
        oracle = get_oracle(name, EOS_ID)

        def batched(oracle: Oracle = oracle) -> OracleLabels:
            return oracle.label(rollins, lengths, references, lengths)

        def python(oracle: Oracle = oracle) -> None:
            for prefix, reference in zip(rollin_rows, ref_rows, strict=True):
                oracle.label_python(prefix, reference)

        def scratch(oracle: Oracle = oracle) -> None:
            for prefix, reference in zip(rollin_rows, ref_rows, strict=True):
                for t in range(len(prefix) + 1):
                    oracle.state_costs(prefix[:t], reference)

        check_agreement(oracle, batched(), rollin_rows, ref_rows)
        label_s, cold_s, python_s = side_by_side(batched, python, args.repeats)
        scratch_s = _calls(scratch, 1)[0] if args.from_scratch else None
        rows.append((name, label_s, cold_s, python_s, scratch_s))

    header = (
        f"{'oracle':<15}{'label (ms)':>12}{'cold':>8}{'python DP (ms)':>16}"
        f"{'speed-up':>10}{'cold':>7}"
    )
    if args.from_scratch:
        header += f"{'per-state API (ms)':>20}{'speed-up':>10}"
    if decode_s is not None:
        header += f"{'label / decode':>16}"
    print()
    print(header)
    print("-" * len(header))
    for name, label_s, cold_s, python_s, scratch_s in rows:
        line = (
            f"{name:<15}{label_s * 1e3:>12.2f}{cold_s * 1e3:>8.2f}{python_s * 1e3:>16.1f}"
            f"{python_s / label_s:>9.0f}×{python_s / cold_s:>6.0f}×"
        )
        if scratch_s is not None:
            line += f"{scratch_s * 1e3:>20.1f}{scratch_s / label_s:>9.0f}×"
        if decode_s is not None:
            line += f"{100 * label_s / decode_s:>15.2f}%"
        print(line)
    if decode_s is not None:
        print(
            f"\ngreedy decode, {args.batch} sources × {args.length} new tokens "
            f"(generate, min_new_tokens={args.length}): {decode_s * 1e3:.1f} ms"
        )
    print(
        "label: back-to-back calls; cold: the call right after a python run (page faults for "
        "the memory glibc gave back)"
    )
    print("targets: speed-up ≥ 20×, label / decode ≤ 10 %")


if __name__ == "__main__":
    main()
