"""Model cards for saved runs: what was trained, how, on what, and how well.

Every run folder gets a ``README.md`` in the Hugging Face model-card layout (YAML metadata,
then Markdown), so a folder pushed to the hub — through the Trainer's own ``push_to_hub`` /
``hub_model_id`` arguments — shows it as its card.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

ALGORITHM_LINES = {
    "bc": "behaviour cloning (teacher forcing on the references)",
    "dagger": "DAgger (Ross, Gordon and Bagnell 2011): roll-ins of β π* + (1 − β) π̂, oracle "
    "labels at every visited state, aggregation",
    "scheduled_sampling": "scheduled sampling (Bengio et al. 2015)",
    "aggrevate": "AggreVaTe / AggreVaTeD with exact Q* soft targets, LOLS for approximate "
    "oracles (Ross & Bagnell 2014; Sun et al. 2017; Chang et al. 2015)",
    "reinforce": "REINFORCE with a moving-average baseline (Williams 1992)",
    "scst": "self-critical sequence training (Rennie et al. 2017)",
    "mixed": "mixed ML + RL, L = γ L_rl + (1 − γ) L_ml (Paulus et al. 2017)",
    "gnmt_mixed": "GNMT's mixed objective, α O_ml + O_rl (Wu et al. 2016)",
    "mixer": "MIXER (Ranzato et al. 2016)",
    "bc_rl": "RL steps interleaved with behaviour-cloning steps",
    "joint": "joint multitask imitation: one policy over a task family (a task prefix on "
    "every source, each row scored by its own task's mask and oracle)",
    "maml": "MAML (Finn et al. 2017): the outer gradient through the inner SGD steps",
    "fomaml": "first-order MAML: the query gradient at the adapted weights",
    "reptile": "Reptile (Nichol et al. 2018): θ ← θ + ε(θ̃ − θ)",
    "adapt": "few-shot adaptation of a trained run on k demonstrations of a task",
    "knn": "k-nearest-neighbour lazy learner: majority vote of the expert actions of the k "
    "nearest stored expert states",
    "lwl": "locally weighted learning: a kernel-weighted vote of the nearest expert states' "
    "actions",
    "cr": "constant reward r = 1 with the token-level policy gradient (the study's control)",
    "bc_cr": "constant reward, one behaviour-cloning step after every RL step",
    "gail": "GAIL (Ho and Ermon 2016): reward −log D(s, a) from a discriminator of policy "
    "against expert state-action pairs",
    "bc_gail": "GAIL with one behaviour-cloning step after every RL step",
    "airl": "AIRL (Fu, Luo and Levine 2018): f = g(s, a) + γ h(s') − h(s), reward f − log π",
    "bc_airl": "AIRL with one behaviour-cloning step after every RL step",
    "maxent_irl": "MaxEnt IRL (Ziebart et al. 2008): p(ζ) ∝ exp R(ζ), the demonstrations' "
    "likelihood ascended (exact on a tag lattice, else importance-sampled), policy on r − log π",
    "bc_maxent_irl": "MaxEnt IRL with one behaviour-cloning step after every RL step",
    "iqlearn": "inverse soft-Q imitation (Garg et al. 2021): logits as soft Q-values, MLE plus "
    "λ (Q − γ V')² on the implied reward",
    "red": "random expert distillation (Wang et al. 2019): reward exp(−σ‖f̂(s, a) − f(s, a)‖²) "
    "from a predictor of a fixed random network trained on expert pairs",
    "bc_red": "random expert distillation with one behaviour-cloning step after every RL step",
    "dril": "DRIL (Brantley, Sun and Henaff 2020): BC steps alternated with policy-gradient "
    "steps on the clipped variance of a bootstrap ensemble",
}
EXPOSURE_KEYS = ("tf_error", "fr_error", "error_gap")
DEFAULT_MODEL = "a tiny T5 built from a config (seqil's default)"


def _fmt(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def model_card(config: Mapping[str, Any], metrics: Mapping[str, Any]) -> str:
    """The card of a run from its saved config (``config.seqil.json``) and metrics."""
    algo = str(config.get("algo", "?"))
    task = str(config.get("task", "?"))
    data = config.get("data") or config.get("dataset") or "the task's embedded default data"
    tags = ["seqil", "imitation-learning", algo.replace("_", "-"), task]
    lines = [
        "---",
        "library_name: transformers",
        "pipeline_tag: text2text-generation",
        "tags:",
        *[f"- {tag}" for tag in tags],
    ]
    if config.get("dataset"):
        lines += ["datasets:", f"- {config['dataset']}"]
    lines += [
        "---",
        "",
        f"# {task} policy trained with `{algo}` (seqil)",
        "",
        f"- **Algorithm:** {ALGORITHM_LINES.get(algo, algo)}.",
        f"- **Task:** `{task}`"
        + (f" with options `{config['task_options']}`" if config.get("task_options") else "")
        + ".",
        f"- **Data:** {data}"
        + (
            f" (first {config['max_train_examples']} training examples)"
            if config.get("max_train_examples")
            else ""
        )
        + ".",
        f"- **Starting model:** {config.get('model') or DEFAULT_MODEL}.",
        f"- **Training:** {_fmt(metrics.get('train_steps', '?'))} steps, learning rate "
        f"{config.get('learning_rate')}, batch {config.get('per_device_train_batch_size')}, "
        f"seed {config.get('seed')}.",
        "",
        f"## Metrics ({config.get('eval_split', 'validation')} split, greedy decoding)",
        "",
        "| metric | value |",
        "|---|---|",
    ]
    for key, value in metrics.items():
        if key in EXPOSURE_KEYS or key.startswith("bleu_") or key == "train_steps":
            continue
        lines.append(f"| {key} | {_fmt(value)} |")
    if all(k in metrics for k in EXPOSURE_KEYS):
        lines += [
            "",
            "## Exposure bias",
            "",
            "Per-token disagreement with the task's oracle on reference prefixes (teacher "
            "forced, TF) and on the policy's own prefixes (free running, FR); `seqil "
            "evaluate --model <this folder>` gives the full report.",
            "",
            "| TF error | FR error | gap (FR − TF) |",
            "|---|---|---|",
            "| " + " | ".join(_fmt(metrics[k]) for k in EXPOSURE_KEYS) + " |",
        ]
    command = config.get("command")
    lines += [
        "",
        "## Reproduce",
        "",
        "```bash",
        command or "# trained through the Python API; the full config is config.seqil.json",
        "```",
        "",
        "The folder holds the model (`from_pretrained`-loadable), the tokenizer, the final "
        "config (`config.seqil.json`), the metrics (`metrics.json`) and per-example "
        "predictions (`predictions.jsonl`).",
    ]
    return "\n".join(lines) + "\n"
