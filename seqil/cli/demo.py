"""The project's main jobs.

- ``seqil demo``: behaviour cloning and DAgger trained side by side on the embedded
  descrambling data (real English), with their dev metrics and exposure-bias errors;
- ``seqil rollout``: the expert oracle and a random policy rolled through every task's
  gymnasium environment — each task's MDP, oracle and metrics end to end, no training.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seqil.mdp.registration import ENVIRONMENTS

TASK_ENVS = {task: env_id for env_id, task in ENVIRONMENTS.items()}


@dataclass(frozen=True)
class PolicyScores:
    """What one policy reached on one task."""

    task: str
    policy: str
    episodes: int
    mean_loss: float
    mean_length: float
    metrics: dict[str, float]


def roll(env, policy: str, episodes: int, rng: np.random.Generator) -> PolicyScores:
    """Run ``episodes`` episodes (examples 0..episodes-1) with ``expert`` or ``random``."""
    from tqdm.auto import tqdm

    base = env.unwrapped
    task = base.task
    predictions: list[str] = []
    references: list[list[str]] = []
    losses: list[float] = []
    lengths: list[int] = []
    count = min(episodes, len(base.dataset))
    for index in tqdm(range(count), desc=f"{task.name:>10} {policy:>6}", leave=False):
        _, info = env.reset(options={"index": index})
        done = False
        steps = 0
        while not done:
            if policy == "expert":
                # The smallest optimal id: deterministic, and optimal whatever the tie.
                action = int(info["optimal_actions"][0])
            else:
                allowed = np.flatnonzero(info["action_mask"])
                action = int(rng.choice(allowed))
            _, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            steps += 1
        predictions.append(info["prediction"])
        references.append(list(base.dataset[index]["references"]))
        losses.append(info["loss"])
        lengths.append(steps)
    metrics = task.compute_metrics(predictions, references)
    return PolicyScores(
        task=task.name,
        policy=policy,
        episodes=count,
        mean_loss=float(np.mean(losses)),
        mean_length=float(np.mean(lengths)),
        metrics=metrics,
    )


def run_demo(tasks: list[str], episodes: int = 100, split: str = "validation", seed: int = 0):
    """Print, per task, the scores the expert and a random allowed-action policy reach."""
    import gymnasium

    import seqil  # noqa: F401  (registers the environments)
    from seqil.errors import UnknownNameError

    for name in tasks:
        if name not in TASK_ENVS:
            raise UnknownNameError("task", name, TASK_ENVS)
    results: list[PolicyScores] = []
    for name in tasks:
        env = gymnasium.make(TASK_ENVS[name], split=split)
        rng = np.random.default_rng(seed)
        base = env.unwrapped
        print(
            f"\n== {name} ({TASK_ENVS[name]}): {len(base.dataset)} {split} examples, "
            f"vocabulary {base.vocab_size}, oracle {base.task.oracle_name} =="
        )
        for policy in ("expert", "random"):
            scores = roll(env, policy, episodes, rng)
            results.append(scores)
            shown = ", ".join(f"{k} {v:.4g}" for k, v in scores.metrics.items())
            print(
                f"  {policy:<6} over {scores.episodes} episodes: oracle loss "
                f"{scores.mean_loss:.3f}, length {scores.mean_length:.1f}; {shown}"
            )
        env.close()
    print(
        "\nThe expert's oracle loss is 0 by construction; its text metrics fall short of "
        "perfect only where the reference holds words outside the training vocabulary "
        "(<unk>)."
    )
    return results


# Every figure here is judged against a reference point a newcomer can read: token Kendall τ
# is 0 for a random order of the bag and 1 for the reference (the text-level τ also charges
# every <unk> and every word cut by truncation, which no ordering can fix).
DEMO_SHOWN = ("token_kendall_tau", "bleu", "exact_match", "tf_error", "fr_error", "error_gap")


def _quiet_libraries() -> None:
    """The libraries' own progress bars (datasets' Map and saving, transformers' weight
    loading and shard writing) would bury the demo's result; seqil's own bars stay."""
    import datasets
    from huggingface_hub.utils import disable_progress_bars
    from transformers.utils import logging as hf_logging

    datasets.disable_progress_bars()
    disable_progress_bars()
    hf_logging.disable_progress_bar()
    hf_logging.set_verbosity_error()


def run_training_demo(
    epochs: float = 40.0,
    seed: int = 0,
    output_dir: str = "runs/demo",
    threads: int | None = None,
    eval_examples: int = 1000,
) -> dict[str, dict[str, float]]:
    """Train BC and DAgger on the default descrambling data, evaluate both for exposure bias
    (``seqil evaluate`` on the validation split) and print the comparison.

    Writes ``<output_dir>/bc`` and ``<output_dir>/dagger`` (run folders),
    ``<output_dir>/eval/<algo>`` (each exposure-bias report) and ``<output_dir>/eval``
    (``compare.md`` and ``fr_error_curves.png``: both policies' free-running error curves).
    """
    import time
    from pathlib import Path

    import torch

    from seqil.algorithms import get_algorithm
    from seqil.algorithms.config import parse_config
    from seqil.evaluation import run_evaluation
    from seqil.evaluation.compare import compare_reports

    if threads:
        torch.set_num_threads(threads)
    _quiet_libraries()
    common = [
        "--task", "descramble", "--seed", str(seed), "--num-train-epochs", str(epochs),
        "--learning-rate", "0.003", "--max-eval-examples", str(eval_examples),
        "--disable-tqdm", "true", "--logging-steps", "100000", "--overwrite-output-dir", "true",
    ]  # fmt: skip
    per_algo = {"bc": [], "dagger": ["--rounds", "4", "--beta-p", "0.5"]}
    results: dict[str, dict[str, float]] = {}
    reports: list[str] = []
    for algo, extra in per_algo.items():
        config_class, train = get_algorithm(algo)
        out = f"{output_dir}/{algo}"
        config = parse_config(config_class, [*common, *extra, "--output-dir", out], algo=algo)
        started = time.time()
        print(f"training {algo} ({epochs:g} epochs' worth of steps) -> {out}", flush=True)
        results[algo] = train(config)
        results[algo]["seconds"] = time.time() - started
        report_dir = f"{output_dir}/eval/{algo}"
        run_evaluation(
            out,
            split="validation",
            max_examples=eval_examples,
            output=report_dir,
            progress=False,
        )
        reports.append(report_dir)
    compare_reports(reports, names=list(per_algo), output=f"{output_dir}/eval")
    print(
        "\nBC vs DAgger on word descrambling (embedded default data, validation split; "
        f"seed {seed}, {torch.get_num_threads()} torch threads):"
    )
    header = f"  {'learner':<8}" + "".join(f"{k:>18}" for k in (*DEMO_SHOWN, "seconds"))
    print(header)
    for algo, metrics in results.items():
        cells = "".join(f"{metrics[k]:>18.4f}" for k in DEMO_SHOWN)
        print(f"  {algo:<8}{cells}{metrics['seconds']:>18.1f}")
    print(
        "\ntoken_kendall_tau: order agreement with the reference, 0 for a random order of "
        "the words, 1 for the reference; bleu, exact_match: higher is better. tf_error / "
        "fr_error: the share of actions outside the oracle's optimal set on reference "
        "prefixes (teacher forced) and on the policy's own (free running); error_gap = FR − TF "
        "is the exposure bias."
    )
    where = Path(output_dir) / "eval"
    print(
        f"exposure-bias reports: {where}/bc/report.md, {where}/dagger/report.md; "
        f"comparison: {where}/compare.md; figure: {where}/fr_error_curves.png"
    )
    return results
