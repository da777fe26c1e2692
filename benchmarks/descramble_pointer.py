"""Does a pointer over the source positions help descrambling? (issue 32 §2: "try the
analogue that suits it … measured the same way" as the aligned-input NER policy was: a plain
HF T5 in a short loop of its own, one variant beside another, dev token τ at equal steps.)

Every variant is the default tiny T5 of the descrambling recipe (``tasks/descramble/configs/
bc.yaml``: d_model 128, batch 32, AdamW at 3e-3 decayed linearly to 0, gradient norm clipped
at 1; dropout 0.1, the recipe's when this was measured — it has none since the sweep), trained
by teacher forcing on the recipe's data and decoded greedily
over the words still in the bag; only the output layer and the decoder's inputs differ:

- ``bag``: the recipe's own policy — the tied output layer's logits, softmax over the words
  left in the bag (what ``action_softmax auto`` computes through the candidate head);
- ``pointer``: a softmax over the unused source **positions** i, scored by the same tied
  logit of the word at i plus a bilinear term (W_q h_t)ᵀ(W_k e_i) / √d on the decoder state
  h_t and the encoder state e_i (Vinyals et al. 2015's pointer, added to the word's logit so
  that at W_q = 0 it is ``bag`` on bags of distinct words; a repeated word gets its count as
  a weight, p(v) ∝ c_v·e^{s_v}); the likelihood of a target word marginalises over the unused
  positions that hold it; the EOS position is the only one allowed once the bag is empty;
- ``pointer_input``: ``pointer``, and the decoder's input at step t is the previous word's
  embedding plus the encoder state of the position it was taken from (the analogue of the
  aligned-input NER policy: the decoder is told which source word it just used).

    OMP_NUM_THREADS=1 python benchmarks/descramble_pointer.py --variants bag,pointer \\
        --steps 2000 --seeds 0 --out runs/pointer

One record per (variant, seed) in ``OUT/VARIANT-seedS.json`` (resumable: a finished record
is read, not rerun); ``--table`` prints the comparison, paired per seed against ``bag``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

VARIANTS = ("bag", "pointer", "pointer_input")
DATA = "../shared/data/sentence_polarity,../shared/data/opennmt_en"
TASK_OPTIONS = {"dev_size": 1000, "test_size": 2000, "max_source_length": 9,
                "max_target_length": 9, "bag_constrained": True}  # fmt: skip


def _align(source: list[int], target: list[int]) -> list[int]:
    """Each target word's source position: the first unused position holding it (-1: a
    word the bag lacks, which the data never has)."""
    used, out = set(), []
    for word in target:
        pos = next((i for i, w in enumerate(source) if w == word and i not in used), -1)
        if pos >= 0:
            used.add(pos)
        out.append(pos)
    return out


class Policy:
    """The T5 with one of the three output layers (module docstring)."""

    def __init__(self, variant: str, vocab: int, pad: int, eos: int, d_model: int) -> None:
        import torch

        from seqil.models.t5 import build_default_model

        self.variant, self.pad, self.eos = variant, pad, eos
        self.model = build_default_model(vocab, pad_id=pad, eos_id=eos, d_model=d_model)
        self.scale = d_model**-0.5 if self.model.config.tie_word_embeddings else 1.0
        self.query = torch.nn.Linear(d_model, d_model, bias=False)
        self.key = torch.nn.Linear(d_model, d_model, bias=False)
        for layer in (self.query, self.key):  # start at the bag policy (bilinear term ≈ 0)
            torch.nn.init.normal_(layer.weight, std=0.02)

    def parameters(self) -> list[Any]:
        extra = [*self.query.parameters(), *self.key.parameters()] if self.variant != "bag" else []
        return [*self.model.parameters(), *extra]

    def train(self, mode: bool = True) -> None:
        self.model.train(mode)

    def encode(self, src: Any, mask: Any) -> Any:
        return self.model.encoder(input_ids=src, attention_mask=mask).last_hidden_state

    def decode(self, enc: Any, mask: Any, prev: Any, prev_pos: Any) -> Any:
        """Decoder states (B, T, d) for the previous words ``prev`` (B, T; the pad start
        first) and their source positions ``prev_pos`` (B, T; -1 for the start)."""
        import torch

        embeds = self.model.decoder.embed_tokens(prev)
        if self.variant == "pointer_input":
            index = prev_pos.clamp(min=0)[..., None].expand(-1, -1, enc.shape[-1])
            gathered = torch.gather(enc, 1, index)
            embeds = embeds + gathered * (prev_pos >= 0)[..., None]
        return self.model.decoder(inputs_embeds=embeds, encoder_hidden_states=enc,
                                  encoder_attention_mask=mask).last_hidden_state  # fmt: skip

    def word_logits(self, hidden: Any) -> Any:
        return self.model.lm_head(hidden * self.scale)  # (B, T, V)

    def position_scores(self, hidden: Any, enc: Any, src: Any) -> Any:
        """(B, T, S): the tied logit of the word at each source position plus the bilinear
        pointer term."""
        import torch

        words = torch.gather(self.word_logits(hidden), 2,
                             src[:, None, :].expand(-1, hidden.shape[1], -1))  # fmt: skip
        q, k = self.query(hidden), self.key(enc)
        return words + q @ k.transpose(1, 2) / math.sqrt(hidden.shape[-1])


def batch_tensors(rows: list[tuple[list[int], list[int]]], pad: int, eos: int) -> dict[str, Any]:
    """Padded sources (the bag, then EOS), targets (then EOS), the target positions and,
    per step, the allowed positions (unused bag positions; EOS once the bag is empty) and
    the target set (unused positions holding the target word)."""
    import torch

    b = len(rows)
    s_len = max(len(s) for s, _ in rows) + 1
    t_len = max(len(t) for _, t in rows) + 1
    src = torch.full((b, s_len), pad, dtype=torch.long)
    tgt = torch.full((b, t_len), -100, dtype=torch.long)
    pos = torch.full((b, t_len), -1, dtype=torch.long)
    allowed = torch.zeros((b, t_len, s_len), dtype=torch.bool)
    target_set = torch.zeros((b, t_len, s_len), dtype=torch.bool)
    for r, (source, target) in enumerate(rows):
        n = len(source)
        src[r, :n] = torch.tensor(source)
        src[r, n] = eos
        tgt[r, : len(target)] = torch.tensor(target)
        tgt[r, len(target)] = eos
        align = _align(source, target)
        pos[r, : len(target)] = torch.tensor(align)
        pos[r, len(target)] = n
        used: set[int] = set()
        for t in range(len(target) + 1):
            free = [i for i in range(n) if i not in used]
            if free:
                allowed[r, t, free] = True
                if t < len(target):
                    target_set[r, t, [i for i in free if source[i] == target[t]]] = True
            else:
                allowed[r, t, n] = True
                target_set[r, t, n] = True
            if t < len(target):
                used.add(align[t])
    mask = src != pad
    mask[torch.arange(b), torch.tensor([len(s) for s, _ in rows])] = True
    return {"src": src, "mask": mask, "tgt": tgt, "pos": pos, "allowed": allowed,
            "target_set": target_set}  # fmt: skip


def _previous(tgt: Any, pos: Any, pad: int) -> tuple[Any, Any]:
    import torch

    prev = torch.cat([torch.full_like(tgt[:, :1], pad), tgt[:, :-1]], 1)
    prev = torch.where(prev < 0, torch.full_like(prev, pad), prev)  # padding steps
    prev_pos = torch.cat([torch.full_like(pos[:, :1], -1), pos[:, :-1]], 1)
    return prev, prev_pos


def loss(policy: Policy, batch: dict[str, Any]) -> Any:
    """The mean over target steps of −log p(target) under the variant's allowed softmax."""
    import torch

    enc = policy.encode(batch["src"], batch["mask"])
    prev, prev_pos = _previous(batch["tgt"], batch["pos"], policy.pad)
    hidden = policy.decode(enc, batch["mask"], prev, prev_pos)
    steps = batch["tgt"] != -100
    if policy.variant == "bag":
        # the positions' words are the bag: the word softmax over the allowed positions' words
        words = policy.word_logits(hidden)
        src = batch["src"][:, None, :].expand(-1, hidden.shape[1], -1)
        # a word is allowed if any unused position holds it (scatter_add: OR over duplicates)
        allowed_words = (
            torch.zeros_like(words, dtype=torch.long).scatter_add_(2, src, batch["allowed"].long())
            > 0
        )
        log_z = torch.logsumexp(words.masked_fill(~allowed_words, -1e9), -1)
        gold = torch.gather(words, 2, batch["tgt"].clamp(min=0)[..., None])[..., 0]
        nll = log_z - gold
    else:
        scores = policy.position_scores(hidden, enc, batch["src"])
        log_z = torch.logsumexp(scores.masked_fill(~batch["allowed"], -1e9), -1)
        gold = torch.logsumexp(scores.masked_fill(~batch["target_set"], -1e9), -1)
        nll = log_z - gold
    return (nll * steps).sum() / steps.sum()


def greedy(policy: Policy, batch: dict[str, Any], eos: int) -> list[list[int]]:
    """Greedy decoding over the unused bag (positions for the pointers, words for ``bag``),
    the decoder rerun on the whole prefix each step (sources of ≤ 8 words)."""
    import torch

    src, mask = batch["src"], batch["mask"]
    b, s_len = src.shape
    n = mask.sum(1) - 1  # bag sizes (the EOS position is n)
    with torch.no_grad():
        enc = policy.encode(src, mask)
        free = mask.clone()
        free[torch.arange(b), n] = False
        prev = torch.full((b, 1), policy.pad, dtype=torch.long)
        prev_pos = torch.full((b, 1), -1, dtype=torch.long)
        outputs: list[list[int]] = [[] for _ in range(b)]
        for _ in range(int(n.max())):
            hidden = policy.decode(enc, mask, prev, prev_pos)[:, -1:]
            if policy.variant == "bag":
                words = policy.word_logits(hidden)[:, 0]
                scores = torch.gather(words, 1, src)  # a word's logit at each of its positions
            else:
                scores = policy.position_scores(hidden, enc, src)[:, 0]
            choice = scores.masked_fill(~free, -1e9).argmax(-1)
            done = ~free.any(1)
            token = torch.gather(src, 1, choice[:, None])[:, 0]
            for r in range(b):
                if not done[r]:
                    outputs[r].append(int(token[r]))
            free[torch.arange(b), choice] = free[torch.arange(b), choice] & done
            prev = torch.cat([prev, torch.where(done, eos, token)[:, None]], 1)
            prev_pos = torch.cat([prev_pos, torch.where(done, n, choice)[:, None]], 1)
    return outputs


def run(variant: str, seed: int, steps: int, d_model: int, dev_examples: int) -> dict[str, Any]:
    import numpy as np
    import torch

    from seqil.mdp.batching import strip_reference
    from seqil.study.baselines import score_outputs
    from seqil.tasks import get_task

    task = get_task("descramble", **TASK_OPTIONS)
    source = DATA.split(",")
    train_raw = task.load(source, split="train")
    dev_raw = task.head(task.load(source, split="validation"), dev_examples)
    tokenizer = task.build_tokenizer(train_raw)
    pad, eos = int(tokenizer.pad_token_id), int(tokenizer.eos_token_id)

    def rows(raw: Any) -> list[tuple[list[int], list[int]]]:
        encoded = task.encode(raw, tokenizer)
        return [(strip_reference(s, eos, pad), strip_reference(t, eos, pad))
                for s, t in zip(encoded["input_ids"], encoded["labels"], strict=True)]  # fmt: skip

    train, dev = rows(train_raw), rows(dev_raw)
    torch.manual_seed(seed)
    policy = Policy(variant, len(tokenizer), pad, eos, d_model)
    optimiser = torch.optim.AdamW(policy.parameters(), lr=3e-3, weight_decay=0.0)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda k: max(0.0, 1 - k / steps))
    rng = np.random.default_rng(seed)
    order: list[int] = []
    start = time.perf_counter()
    policy.train()
    for step in range(steps):
        if len(order) < 32:
            order += list(rng.permutation(len(train)))
        picked, order = order[:32], order[32:]
        value = loss(policy, batch_tensors([train[i] for i in picked], pad, eos))
        optimiser.zero_grad()
        value.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        optimiser.step()
        schedule.step()
        if step % 500 == 0:
            print(f"{variant} seed {seed} step {step}: loss {value.item():.3f}", flush=True)
    minutes = (time.perf_counter() - start) / 60
    policy.train(False)
    outputs = []
    for i in range(0, len(dev), 250):
        outputs += greedy(policy, batch_tensors(dev[i : i + 250], pad, eos), eos)
    scores = score_outputs(task, tokenizer, dev_raw, outputs, [t for _, t in dev])
    return {"variant": variant, "seed": seed, "steps": steps, "d_model": d_model,
            "dev_examples": len(dev), "train_minutes": minutes,
            "token_kendall_tau": scores["token_kendall_tau"],
            "exact_match": scores.get("exact_match")}  # fmt: skip


def table(out: Path) -> str:
    from seqil.study.report import t_interval

    records = [json.loads(p.read_text()) for p in sorted(out.glob("*-seed*.json"))]
    by = {(r["variant"], r["seed"]): r for r in records}
    lines = ["| variant | seeds | dev token τ (mean; per seed) | − bag, paired | minutes |",
             "|---|---|---|---|---|"]  # fmt: skip
    for variant in VARIANTS:
        mine = sorted((r for r in records if r["variant"] == variant), key=lambda r: r["seed"])
        if not mine:
            continue
        taus = [r["token_kendall_tau"] for r in mine]
        diffs = [r["token_kendall_tau"] - by[("bag", r["seed"])]["token_kendall_tau"]
                 for r in mine if ("bag", r["seed"]) in by]  # fmt: skip
        interval = t_interval(diffs)
        diff = (
            "–"
            if variant == "bag" or not diffs
            else (
                f"{sum(diffs) / len(diffs):+.3f}"
                + (f" [{interval[0]:+.3f}, {interval[1]:+.3f}]" if interval else "")
            )
        )
        lines.append(f"| {variant} | {len(mine)} | {sum(taus) / len(taus):.3f}; "
                     + ", ".join(f"{t:.3f}" for t in taus) + f" | {diff} | "
                     f"{sum(r['train_minutes'] for r in mine) / len(mine):.1f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--d-model", type=int, default=128)
    parser.add_argument("--dev-examples", type=int, default=1000)
    parser.add_argument("--out", default="runs/pointer")
    parser.add_argument("--table", action="store_true", help="print the table of OUT only")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if not args.table:
        out.mkdir(parents=True, exist_ok=True)
        for variant in args.variants.split(","):
            if variant not in VARIANTS:
                parser.error(f"--variants: {variant!r} is not one of {', '.join(VARIANTS)}")
            for seed in (int(s) for s in args.seeds.split(",")):
                record = out / f"{variant}-seed{seed}.json"
                if record.is_file():
                    continue
                result = run(variant, seed, args.steps, args.d_model, args.dev_examples)
                partial = record.with_suffix(".partial")
                partial.write_text(json.dumps(result, indent=2) + "\n")
                partial.replace(record)
                print(json.dumps(result), flush=True)
    print(table(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
