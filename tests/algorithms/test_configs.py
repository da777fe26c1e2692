"""Every task config validates; the parser applies defaults → YAML → command line."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import pytest
import yaml

from seqil.algorithms import FAMILY_ALGORITHMS, get_algorithm, list_algorithms
from seqil.algorithms.config import parse_config
from seqil.errors import SeqilError

REPO = Path(__file__).resolve().parents[2]
CONFIGS = sorted(REPO.glob("tasks/*/configs/*.yaml"))


def test_every_task_has_a_config_per_algorithm() -> None:
    for task in ("descramble", "ner", "summarize"):
        names = {p.stem for p in (REPO / "tasks" / task / "configs").glob("*.yaml")}
        assert set(list_algorithms()) - FAMILY_ALGORITHMS <= names, task
    family = {
        p.stem.split(".")[0] for p in (REPO / "tasks" / "multitask" / "configs").glob("*.yaml")
    }
    assert family == set(FAMILY_ALGORITHMS)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: f"{p.parent.parent.name}/{p.name}")
def test_task_config_validates(path: Path, tmp_path: Path) -> None:
    """Each YAML parses into its learner's config with every field as the file writes it
    (``ALGO.yaml``, or ``ALGO.VARIANT.yaml`` for a second recipe of one learner)."""
    written = yaml.safe_load(path.read_text(encoding="utf-8"))
    folder = path.parent.parent.name
    # The family recipes name the family's task: multitask, or pooled (unlabelled experts).
    tasks = {"multitask", "pooled"} if folder == "multitask" else {folder}
    assert isinstance(written, dict) and written["task"] in tasks
    algo = path.stem.split(".")[0]
    config_class, _ = get_algorithm(algo)
    args = ["--output-dir", str(tmp_path)]
    config = parse_config(config_class, args, yaml_file=str(path))
    assert config.algo == algo  # the learner's own default: no override sets it here
    for key, value in written.items():
        parsed = getattr(config, key)
        assert (parsed.value if isinstance(parsed, Enum) else parsed) == value, key


def test_command_line_overrides_yaml(tmp_path: Path) -> None:
    yaml_file = tmp_path / "c.yaml"
    yaml_file.write_text("task: ner\nrounds: 3\nlearning_rate: 0.01\n", encoding="utf-8")
    config_class, _ = get_algorithm("dagger")
    config = parse_config(
        config_class,
        ["--rounds", "5", "--output-dir", str(tmp_path / "run")],
        yaml_file=str(yaml_file),
    )
    assert (config.task, config.rounds, config.learning_rate) == ("ner", 5, 0.01)
    assert config.beta(0) == 1.0 and config.beta(2) == 0.25


def test_bad_configs_are_clear_errors(tmp_path: Path) -> None:
    config_class, _ = get_algorithm("dagger")
    bad = tmp_path / "bad.yaml"
    bad.write_text("rounds: 2\nroundz: 3\n", encoding="utf-8")
    with pytest.raises(SeqilError, match=r"bad.yaml: unknown config field\(s\) roundz"):
        parse_config(config_class, [], yaml_file=str(bad))
    with pytest.raises(SeqilError, match="rounds must be >= 1"):
        parse_config(config_class, ["--rounds", "0", "--output-dir", str(tmp_path)])
    with pytest.raises(SeqilError, match="unknown task"):
        parse_config(config_class, ["--task", "parsing", "--output-dir", str(tmp_path)])
    with pytest.raises(SeqilError, match="unknown option"):
        parse_config(config_class, ["--no-such-option", "1"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--learning-rate", "-1"], "learning_rate must be > 0, got -1.0"),
        (["--learning-rate", "nan"], "learning_rate must be > 0, got nan"),
        (["--num-train-epochs", "-2"], "num_train_epochs must be > 0"),
        (["--max-steps", "0"], r"max_steps must be >= 1, or -1 \(epochs\), got 0"),
        (["--per-device-eval-batch-size", "0"], "per_device_eval_batch_size must be >= 1"),
        (["--gradient-accumulation-steps", "0"], "gradient_accumulation_steps must be >= 1"),
        (["--warmup-steps", "-1"], "warmup_steps must be >= 0"),
        (["--weight-decay", "-1"], "weight_decay must be >= 0"),
        (["--max-grad-norm", "-0.5"], "max_grad_norm must be >= 0"),
        (["--adam-beta2", "1"], r"adam_beta2 must be in \[0, 1\)"),
        (["--adam-epsilon", "0"], "adam_epsilon must be > 0"),
        (["--label-smoothing-factor", "1"], "label_smoothing_factor must be in"),
        (["--seed", "-3"], "seed must be >= 0"),
        (["--num-heads", "0"], "num_heads must be >= 1"),
        (["--d-ff", "0"], "d_ff must be >= 1"),
        (["--logging-steps", "0"], "logging_steps must be > 0"),
        # The Trainer's own ValueError becomes a one-line SeqilError too.
        (["--load-best-model-at-end", "true", "--eval-strategy", "steps"], "save and eval"),
    ],
)
def test_bad_trainer_numbers_are_seqil_errors(args: list[str], message: str, tmp_path) -> None:
    config_class, _ = get_algorithm("dagger")
    with pytest.raises(SeqilError, match=message) as info:
        parse_config(config_class, [*args, "--output-dir", str(tmp_path)])
    assert "\n" not in str(info.value)


def test_epochs_do_not_matter_under_a_step_budget(tmp_path: Path) -> None:
    config_class, _ = get_algorithm("bc")
    config = parse_config(
        config_class, ["--max-steps", "5", "--num-train-epochs", "0", "--output-dir", str(tmp_path)]
    )
    assert config.max_steps == 5


@pytest.mark.parametrize(
    ("line", "message"),
    [
        # Each of these used to become an argparse default that skips the type: a TypeError
        # once data and model were loaded, or 118 lines of usage naming no file.
        ("rounds: [1, 2]", r"y.yaml: rounds: expected an integer, got \[1, 2\]"),
        ("rounds: 2.5", "y.yaml: rounds: expected an integer, got 2.5"),
        ("num_train_epochs: ten", "y.yaml: num_train_epochs: expected a number, got 'ten'"),
        ("use_cpu: maybe", "y.yaml: use_cpu: expected true or false, got 'maybe'"),
        ("save_strategy: no", r"y.yaml: save_strategy: expected one of no, .* got False \(YAML"),
        ("lr_scheduler_type: wavy", "y.yaml: lr_scheduler_type: expected one of linear"),
        ("task: [ner]", r"y.yaml: task: expected a string, got \['ner'\]"),
    ],
)
def test_yaml_values_are_typed_like_the_command_line(
    line: str, message: str, tmp_path: Path
) -> None:
    yaml_file = tmp_path / "y.yaml"
    yaml_file.write_text(line + "\n", encoding="utf-8")
    config_class, _ = get_algorithm("dagger")
    with pytest.raises(SeqilError, match=message) as info:
        parse_config(config_class, ["--output-dir", str(tmp_path)], yaml_file=str(yaml_file))
    assert "\n" not in str(info.value)


def test_yaml_values_convert_like_the_command_line(tmp_path: Path) -> None:
    """What the command line would accept, YAML does too: PyYAML's "1e-3" string is a
    float, an integer is a float where one is wanted, a quoted choice is the choice, a
    mapping is the task options."""
    yaml_file = tmp_path / "y.yaml"
    yaml_file.write_text(
        'learning_rate: 1e-3\nnum_train_epochs: 3\nsave_strategy: "no"\nrounds: "3"\n'
        "task: ner\ntask_options: {oracle: span}\nreport_to: [none]\n",
        encoding="utf-8",
    )
    config_class, _ = get_algorithm("dagger")
    config = parse_config(config_class, ["--output-dir", str(tmp_path)], yaml_file=str(yaml_file))
    assert config.learning_rate == 0.001 and isinstance(config.learning_rate, float)
    assert config.num_train_epochs == 3.0 and config.rounds == 3
    assert config.save_strategy.value == "no"
    assert config.task_kwargs()["oracle"] == "span"


def test_a_bad_command_line_value_is_one_line(tmp_path: Path) -> None:
    """argparse used to print the usage of every Trainer option above the error."""
    config_class, _ = get_algorithm("dagger")
    with pytest.raises(SeqilError, match="argument --rounds: invalid int value: '2.5'") as info:
        parse_config(config_class, ["--rounds", "2.5", "--output-dir", str(tmp_path)])
    assert "\n" not in str(info.value) and "--help" in str(info.value)


def test_one_spelling_of_learner_names_and_the_other_as_an_alias(tmp_path: Path) -> None:
    """Names used to mix bc-gail with bc_rl; the registry spells them with underscores and
    reads the talk's dashes wherever a name is read."""
    from seqil.algorithms import canonical_name
    from seqil.study.config import parse_study

    assert all("-" not in name for name in list_algorithms())
    assert {"bc_gail", "bc_airl", "bc_cr", "bc_red", "bc_rl"} <= set(list_algorithms())
    assert canonical_name("bc-gail") == "bc_gail" and canonical_name("bc-rl") == "bc_rl"
    assert canonical_name("my-variant") == "my-variant"  # a row label passes through
    assert get_algorithm("bc-gail") == get_algorithm("bc_gail")
    config_class, _ = get_algorithm("bc-red")
    config = parse_config(config_class, ["--output-dir", str(tmp_path)], algo="bc-red")
    assert config.algo == "bc_red"
    study = parse_study(
        {"output_dir": str(tmp_path), "tasks": {"descramble": None},
         "learners": ["bc", {"name": "bc-gail", "init": "bc"}, "gail"], "seeds": [0]},
    )  # fmt: skip
    assert [(lr.name, lr.algo) for lr in study.learners][1] == ("bc_gail", "bc_gail")


def test_the_tiny_t5s_shape_options_reach_the_model(tmp_path: Path) -> None:
    """--num-heads, --d-kv and --d-ff (and --d-model, --num-layers) build the default T5
    with those fields, and the saved config records them."""
    from seqil.algorithms.setup import prepare

    config_class, _ = get_algorithm("bc")
    config = parse_config(config_class, ["--task", "descramble", "--output-dir", str(tmp_path),
                                         "--d-model", "32", "--num-layers", "3",
                                         "--num-heads", "2", "--d-kv", "8", "--d-ff", "96",
                                         "--max-train-examples", "8"])  # fmt: skip
    model = prepare(config).model.config
    assert (model.d_model, model.num_layers, model.num_decoder_layers) == (32, 3, 3)
    assert (model.num_heads, model.d_kv, model.d_ff) == (2, 8, 96)
