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


DEMO_SHOWN = ("kendall_tau", "bleu", "exact_match", "oracle_loss", "tf_error", "fr_error")


def run_training_demo(
    epochs: float = 40.0, seed: int = 0, output_dir: str = "runs/demo", threads: int | None = None
) -> dict[str, dict[str, float]]:
    """Train BC and DAgger on the default descrambling data and print the comparison."""
    import time

    from seqil.algorithms import get_algorithm
    from seqil.algorithms.config import parse_config

    if threads:
        import torch

        torch.set_num_threads(threads)
    common = [
        "--task", "descramble", "--seed", str(seed), "--num-train-epochs", str(epochs),
        "--learning-rate", "0.003", "--max-eval-examples", "1000", "--disable-tqdm", "true",
        "--logging-steps", "100000", "--overwrite-output-dir", "true",
    ]  # fmt: skip
    per_algo = {"bc": [], "dagger": ["--rounds", "4", "--beta-p", "0.5"]}
    results: dict[str, dict[str, float]] = {}
    for algo, extra in per_algo.items():
        config_class, train = get_algorithm(algo)
        out = f"{output_dir}/{algo}"
        config = parse_config(config_class, [*common, *extra, "--output-dir", out], algo=algo)
        started = time.time()
        print(f"training {algo} ({epochs:g} epochs' worth of steps) -> {out}", flush=True)
        results[algo] = train(config)
        results[algo]["seconds"] = time.time() - started
    print("\nBC vs DAgger on word descrambling (embedded default data, validation split):")
    header = f"  {'learner':<8}" + "".join(f"{k:>14}" for k in (*DEMO_SHOWN, "seconds"))
    print(header)
    for algo, metrics in results.items():
        cells = "".join(f"{metrics[k]:>14.4f}" for k in DEMO_SHOWN)
        print(f"  {algo:<8}{cells}{metrics['seconds']:>14.1f}")
    print(
        "\nkendall_tau and bleu: higher is better; oracle_loss (Kendall-tau distance to the "
        "reference), tf_error / fr_error (per-token disagreement with the oracle on reference "
        "/ own prefixes): lower is better."
    )
    return results
