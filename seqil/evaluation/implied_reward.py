"""What Wulfmeier et al. (2024) measure of an inverse-RL language policy, for any seqil run:
does the reward its logits imply rank its own samples as the task's metric does, and what
quality–diversity trade-off do its samples make (docs/design.md §4.14).

- **Implied-reward correlation.** k samples per source (softmax(z/τ) under the task mask);
  each sample's accumulated implied reward Σ_t r_t with r_t = Q(s_t, a_t) − γ V(s_{t+1}),
  Q the logits over the allowed actions, V their logsumexp, V = 0 after EOS (the
  ``iqlearn`` reading; for an MLE policy the same quantity, which is what the paper
  compares); Spearman's ρ between it and the sample's task metric, over all samples
  (``spearman``) and within each source's k samples averaged over sources
  (``spearman_within``: source difficulty removed).
- **Quality–diversity.** For each temperature, the mean task metric of the samples and
  their distinct-2 (distinct bigrams / bigrams among each source's k samples, averaged).

    python -m seqil.evaluation.implied_reward runs/iqlearn --split validation \\
        --samples 4 --temperatures 0.5,1,1.5 --max-examples 200 --output iq.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import torch

from seqil.errors import SeqilError

#: The per-sample score of each task: the task READMEs' headline metric.
SAMPLE_METRICS = {"ner": "span_f1", "descramble": "token_kendall_tau", "summarize": "rougeL"}


def distinct_n(outputs: Sequence[Sequence[int]], n: int = 2) -> float:
    """Distinct n-grams over all n-grams of a set of outputs (1.0 when none has n tokens)."""
    grams = [tuple(o[i : i + n]) for o in outputs for i in range(len(o) - n + 1)]
    return len(set(grams)) / len(grams) if grams else 1.0


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's ρ (scipy), NaN where either side is constant."""
    from scipy.stats import spearmanr

    if len(set(x)) < 2 or len(set(y)) < 2:
        return float("nan")
    return float(spearmanr(x, y).statistic)


def sample_rewards(
    model: Any,
    actions: Any,
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    *,
    samples: int,
    temperature: float,
    max_length: int,
    eos_id: int,
    pad_id: int,
    discount: float,
    generator: torch.Generator,
) -> tuple[list[list[int]], torch.Tensor]:
    """(the B·k samples' token ids, EOS stripped; [B·k] their accumulated implied rewards)."""
    from seqil.mdp.actions import state_masks
    from seqil.mdp.rollin import roll_in
    from seqil.mdp.soft_q import implied_rewards

    source = input_ids.repeat_interleave(samples, dim=0)
    attention = attention_mask.repeat_interleave(samples, dim=0)
    rolled = roll_in(
        model, source, attention, max_length=max_length, eos_id=eos_id, pad_id=pad_id,
        action_mask=actions, sample=True, temperature=temperature, generator=generator,
    )  # fmt: skip
    tokens = rolled.tokens
    mask = torch.arange(tokens.shape[1]).unsqueeze(0) < rolled.lengths.unsqueeze(1)
    start = model.config.decoder_start_token_id
    start = pad_id if start is None else int(start)
    decoder = torch.cat([torch.full_like(tokens[:, :1], start), tokens[:, :-1]], dim=1)
    logits = model(input_ids=source, attention_mask=attention, decoder_input_ids=decoder).logits
    allowed = state_masks(actions, source, tokens, tokens.shape[1], logits.shape[-1])
    reward, _, _ = implied_rewards(logits, tokens, mask, allowed, discount)
    outputs = []
    for row, n in zip(tokens.tolist(), rolled.lengths.tolist(), strict=True):
        row = row[: int(n)]
        outputs.append(row[:-1] if row and row[-1] == eos_id else row)
    return outputs, reward.sum(dim=1)


def per_sample_scores(task: Any, tokenizer: Any, outputs, references, encoded_refs) -> list[float]:
    """The task's headline metric of each sample (token scores where the task has them)."""
    metric = SAMPLE_METRICS.get(task.name)
    if metric is None:
        raise SeqilError(f"no per-sample metric for task {task.name!r}")
    token = task.token_scores(outputs, encoded_refs)
    if metric in token:
        return [float(v) for v in token[metric]]
    texts = [task.decode(o, tokenizer) for o in outputs]
    return [float(task.compute_metrics([t], [r])[metric]) for t, r in zip(texts, references,
                                                                         strict=True)]  # fmt: skip


def measure(
    run: str,
    *,
    split: str = "validation",
    samples: int = 4,
    temperatures: Sequence[float] = (1.0,),
    max_examples: int | None = 200,
    discount: float = 1.0,
    batch_size: int = 16,
    seed: int = 0,
) -> dict[str, Any]:
    """Both measurements for a run folder; one entry per temperature."""
    from seqil.evaluation import load_run_split
    from seqil.mdp.actions import TaskActions
    from seqil.mdp.batching import IGNORE_INDEX, pad_batch

    if samples < 2:
        raise SeqilError(f"--samples must be >= 2 (a correlation within a source), got {samples}")
    loaded = load_run_split(run, split=split, max_examples=max_examples)
    task, tokenizer, model = loaded.task, loaded.tokenizer, loaded.model.eval()
    actions = TaskActions(task, tokenizer, int(model.config.vocab_size))
    rows = loaded.encoded.select_columns(["input_ids", "labels"])
    references = [list(r) for r in loaded.raw["references"]]
    eos, pad = int(tokenizer.eos_token_id), int(tokenizer.pad_token_id)
    out: dict[str, Any] = {
        "run": str(run),
        "task": task.name,
        "split": split,
        "examples": len(rows),
        "samples": samples,
        "by_temperature": [],
    }
    for temperature in temperatures:
        generator = torch.Generator().manual_seed(seed)
        rewards: list[float] = []
        scores: list[float] = []
        within: list[float] = []
        diversity: list[float] = []
        with torch.no_grad():
            for begin in range(0, len(rows), batch_size):
                chunk = rows[begin : begin + batch_size]
                input_ids = pad_batch(chunk["input_ids"], pad)
                attention_mask = (input_ids != pad).long()
                outputs, total = sample_rewards(
                    model, actions, input_ids, attention_mask,
                    samples=samples, temperature=float(temperature),
                    max_length=task.max_target_length, eos_id=eos, pad_id=pad,
                    discount=discount, generator=generator,
                )  # fmt: skip
                refs = [
                    [t for t in row if t not in (IGNORE_INDEX, pad, eos)]
                    for row in chunk["labels"] for _ in range(samples)
                ]  # fmt: skip
                text_refs = [r for r in references[begin : begin + batch_size]
                             for _ in range(samples)]  # fmt: skip
                got = per_sample_scores(task, tokenizer, outputs, text_refs, refs)
                rewards += total.tolist()
                scores += got
                for s in range(0, len(outputs), samples):
                    rho = spearman(total[s : s + samples].tolist(), got[s : s + samples])
                    if rho == rho:  # not NaN
                        within.append(rho)
                    diversity.append(distinct_n(outputs[s : s + samples], 2))
        out["by_temperature"].append({
            "temperature": float(temperature),
            "metric": SAMPLE_METRICS[task.name],
            "mean_metric": sum(scores) / len(scores),
            "distinct_2": sum(diversity) / len(diversity),
            "spearman": spearman(rewards, scores),
            "spearman_within": sum(within) / len(within) if within else float("nan"),
            "sources_with_spread": len(within),
            "mean_implied_reward": sum(rewards) / len(rewards),
        })  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m seqil.evaluation.implied_reward", description=__doc__.splitlines()[0]
    )
    parser.add_argument("run", help="a seqil run folder")
    parser.add_argument("--split", default="validation")
    parser.add_argument("--samples", type=int, default=4, help="samples per source (>= 2)")
    parser.add_argument("--temperatures", default="1.0", help="comma-separated, e.g. 0.5,1,1.5")
    parser.add_argument("--max-examples", type=int, default=200)
    parser.add_argument("--discount", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", help="write the result as JSON here")
    args = parser.parse_args(argv)
    try:
        temperatures = [float(t) for t in args.temperatures.split(",") if t.strip()]
        result = measure(
            args.run, split=args.split, samples=args.samples, temperatures=temperatures,
            max_examples=args.max_examples, discount=args.discount, seed=args.seed,
        )  # fmt: skip
    except (SeqilError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=2)
    if args.output:
        from seqil.runs import write_json_atomic

        write_json_atomic(args.output, result)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
