"""``seqil demo``: the expert oracle and a random policy rolled through every environment.

Until the learners exist this is the project's main job: it shows each task's MDP, its
oracle and its metrics working end to end on the embedded default data.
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
