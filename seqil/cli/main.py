"""The ``seqil`` command line.

Sub-commands import what they need when they run, so ``seqil --help`` stays instant
(torch + transformers cost several seconds per process).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def _build_parser() -> argparse.ArgumentParser:
    # Both registries are plain dicts: naming them costs no torch / transformers import.
    from seqil.algorithms import list_algorithms
    from seqil.tasks import list_single_tasks, list_tasks

    tasks = list_tasks()
    parser = argparse.ArgumentParser(
        prog="seqil",
        description="Sequence generation as imitation learning: token-level MDPs, expert "
        "oracles and learners for Hugging Face seq2seq policies.",
    )
    from seqil import __version__

    parser.add_argument("--version", action="version", version=f"seqil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    train = sub.add_parser(
        "train",
        help=f"train a policy with a learner ({', '.join(list_algorithms())})",
        description="Train a policy. Any config field is an option (--learning-rate 3e-4, "
        "--rounds 6 …); see `seqil train --algo ALGO --help` for the learner's fields. "
        "Sources are applied in order: the learner's defaults, --config YAML, the command line.",
        add_help=False,
        allow_abbrev=False,
    )
    train.add_argument("--algo", default="bc", help="the learner (default: bc)")
    train.add_argument("--config", default=None, help="a YAML file of config fields")
    train.add_argument("-h", "--help", action="store_true", help="show the learner's options")
    train.set_defaults(func=_cmd_train)

    adapt = sub.add_parser(
        "adapt",
        help="adapt a trained run to a task from k demonstrations (few-shot)",
        description="Fine-tune any run folder (meta-trained, joint or plain) on k "
        "demonstrations of a task and write a run folder `seqil evaluate` reads. Tokens the "
        "task needs and the run lacks (new tags, a new task prefix) are added and the "
        "embeddings resized; the run records which (added_tokens in config.seqil.json).",
    )
    adapt.add_argument("--model", required=True, help="the run folder to adapt")
    adapt.add_argument("--task", required=True, help="a seqil task, or a task of --family")
    adapt.add_argument("--data", default=None, help="the task's data (paths, comma-separated)")
    adapt.add_argument("--family", default=None, help="a family file that holds --task")
    adapt.add_argument("--name", default=None, help="the task's name (prefix) in a family run")
    adapt.add_argument("--task-options", default=None, help="JSON task options")
    adapt.add_argument("--shots", type=int, default=5, help="k demonstrations (default 5)")
    adapt.add_argument("--steps", type=int, default=20, help="optimizer steps (default 20)")
    adapt.add_argument("--learner", default="bc", help="bc or dagger (default bc)")
    adapt.add_argument("--rounds", type=int, default=2, help="dagger: roll-in rounds")
    adapt.add_argument("--beta", type=float, default=0.5, help="dagger: β of round r = beta^r")
    adapt.add_argument("--optimizer", default="adam", help="sgd or adam (default adam)")
    adapt.add_argument("--learning-rate", type=float, default=1e-3, help="step size")
    adapt.add_argument("--batch-size", type=int, default=16, help="demonstrations per step")
    adapt.add_argument("--seed", type=int, default=0, help="which k, and the batch order")
    adapt.add_argument("--eval-split", default="validation", help="split scored at the end")
    adapt.add_argument("--max-eval-examples", type=int, default=500, help="of that split")
    adapt.add_argument("--output-dir", required=True, help="the adapted run's folder")
    adapt.add_argument(
        "--overwrite-output-dir", action="store_true", help="replace a run already there"
    )
    adapt.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    adapt.set_defaults(func=_cmd_adapt)

    evaluate = sub.add_parser(
        "evaluate",
        help="evaluate a trained policy for exposure bias (report.json, report.md, plots)",
        description="Evaluate a policy on a split: task metrics under greedy and beam "
        "decoding, teacher-forced vs free-running per-token error, per-position error "
        "curves, error accumulation (AccErr / ExAccErr), recovery rate, oracle regret and "
        "degeneration. A seqil run folder supplies its task, task options and data.",
    )
    evaluate.add_argument("--model", required=True, help="a run folder, saved model or hub name")
    evaluate.add_argument("--task", default=None, help="task (default: the run's)")
    evaluate.add_argument("--data", default=None, help="local data path(s), comma-separated")
    evaluate.add_argument("--dataset", default=None, help="a Hugging Face hub data set name")
    evaluate.add_argument("--split", default="test", help="train, validation or test")
    evaluate.add_argument("--beams", default="1", help="beam widths, comma-separated (1,5)")
    evaluate.add_argument("--max-examples", type=int, default=None, help="first N examples")
    evaluate.add_argument("--output", default=None, help="report folder (default: none)")
    evaluate.add_argument(
        "--teacher", default=None, help="a teacher model: per-step error = KL(teacher ‖ policy)"
    )
    evaluate.add_argument("--task-options", default=None, help="JSON task options (override)")
    evaluate.add_argument("--batch-size", type=int, default=64, help="examples per batch")
    evaluate.add_argument(
        "--min-count", type=int, default=10,
        help="positions with fewer examples are left out of the fit and accumulation",
    )  # fmt: skip
    evaluate.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    evaluate.add_argument(
        "--floors", action="store_true",
        help="also score the task's strongest floor (lookup tagger, position sort, lead-k; "
        "fitted on the run's training split) and its trivial one on the same rows, first",
    )  # fmt: skip
    evaluate.add_argument(
        "--trust-remote-code", action="store_true", help="run code shipped with a hub model"
    )
    evaluate.set_defaults(func=_cmd_evaluate)

    compare = sub.add_parser(
        "compare",
        help="compare several evaluation reports side by side",
        description="Print (and with --output write) the task metrics and exposure-bias "
        "figures of several `seqil evaluate` reports side by side, and plot their "
        "free-running error curves together.",
    )
    compare.add_argument("reports", nargs="+", help="report folders (or report.json files)")
    compare.add_argument("--names", default=None, help="column names, comma-separated")
    compare.add_argument("--output", default=None, help="folder for compare.md and the plot")
    compare.set_defaults(func=_cmd_compare)

    envs = sub.add_parser("envs", help="list the gymnasium environments and their spaces")
    envs.set_defaults(func=_cmd_envs)

    demo = sub.add_parser(
        "demo",
        help="train BC and DAgger on the embedded descrambling data and compare them",
        description="The main job: behaviour cloning and DAgger trained on the embedded "
        "descrambling data (real English from CPython's documentation) at equal gradient "
        "steps; prints their dev metrics (token Kendall tau: 0 for a random order, 1 for the "
        "reference), their teacher-forced / free-running errors and gap, and writes both "
        "exposure-bias reports with a comparison figure under OUTPUT_DIR/eval.",
    )
    demo.add_argument("--epochs", type=float, default=40.0, help="BC epochs (= step budget)")
    demo.add_argument("--seed", type=int, default=0, help="random seed")
    demo.add_argument(
        "--output-dir", default="runs/demo", help="where the runs and their reports go"
    )
    demo.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    demo.set_defaults(func=_cmd_demo)

    rollout = sub.add_parser(
        "rollout",
        help="roll the expert oracle (and a random policy) through every task's environment",
        description="Roll the expert oracle and a uniformly random allowed-action policy "
        "through each task's gymnasium environment on its embedded default data, and print "
        "the task metrics each reaches.",
    )
    # The family tasks have no data of their own (their family file names each task's).
    single = list_single_tasks()
    rollout.add_argument(
        "--tasks", default=",".join(single), help=f"comma-separated (default: {','.join(single)})"
    )
    rollout.add_argument("--episodes", type=int, default=100, help="episodes per task, policy")
    rollout.add_argument("--split", default="validation", help="split to draw episodes from")
    rollout.add_argument("--seed", type=int, default=0, help="random seed")
    rollout.set_defaults(func=_cmd_rollout)

    study = sub.add_parser(
        "study",
        help="run a grid of tasks × learners × seeds and report it (rliable statistics)",
        description="Run every cell of a study (one `seqil train` run and its test "
        "evaluation per task, learner, seed and share of the demonstrations; finished cells "
        "are skipped, so a study resumes), then write OUTPUT_DIR/report.md, report.json and "
        "PNG figures: per task and aggregated over tasks on normalised scores (0 = a random "
        "allowed-action policy, 1 = the oracle), mean, median, IQM and optimality gap with "
        "stratified-bootstrap 95 % intervals, performance profiles and the probability that "
        "bc_X improves on X. Exit status 1 when some cell failed (the report covers the rest).",
    )
    study.add_argument("--config", required=True, help="the study YAML file (studies/*.yaml)")
    study.add_argument("--jobs", type=int, default=None, help="cells at a time (default: config)")
    study.add_argument("--output-dir", default=None, help="where the cells and report go")
    study.add_argument("--dry-run", action="store_true", help="print the cells and stop")
    study.add_argument(
        "--report-only", action="store_true", help="rebuild the report from finished cells"
    )
    study.add_argument("--no-progress", action="store_true", help="no progress bar")
    study.add_argument(
        "--export",
        metavar="DIR",
        help="after the report, copy it and every finished cell's records (score, metrics, "
        "config; no weights) into DIR, itself an output folder --report-only reads",
    )
    study.set_defaults(func=_cmd_study)

    data = sub.add_parser(
        "data",
        help="load a task's data (default, local path or hub name) and show a few examples",
    )
    data.add_argument("--task", required=True, help=f"one of {', '.join(tasks)}")
    data.add_argument("--data", default=None, help="a local file or folder (default: embedded)")
    data.add_argument("--dataset", default=None, help="a Hugging Face hub data set name")
    data.add_argument("--split", default="train", help="train, validation or test")
    data.add_argument("--show", type=int, default=3, help="how many examples to print")
    data.set_defaults(func=_cmd_data)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    args, rest = parser.parse_known_args(argv)
    if rest and args.command != "train":
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args.rest = rest
    from seqil.errors import SeqilError

    try:
        return int(args.func(args) or 0)
    except SeqilError as error:
        print(f"seqil: error: {error}", file=sys.stderr)
        return 2
    except FileNotFoundError as error:
        print(f"seqil: error: no such file or directory: {error.filename}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("seqil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader (head, less) closed the pipe early: not an error of ours.
        import os

        sys.stdout = open(os.devnull, "w")  # noqa: SIM115  (silences the exit-time flush)
        return 0


# ---------------------------------------------------------------------- sub-commands
def _cmd_train(args: argparse.Namespace) -> int:
    from seqil.algorithms import get_algorithm
    from seqil.algorithms.config import parse_config

    config_class, train = get_algorithm(args.algo)
    if args.help:
        print(_train_help(args.algo, config_class))
        return 0
    import shlex

    config = parse_config(config_class, args.rest, yaml_file=args.config, algo=args.algo)
    if config.command is None:
        words = ["seqil", "train", "--algo", args.algo]
        words += ["--config", args.config] if args.config else []
        config.command = " ".join(shlex.quote(w) for w in [*words, *args.rest])
    metrics = train(config)
    print(f"\n{args.algo} on {config.task} ({config.eval_split}), saved in {config.output_dir}:")
    for key, value in metrics.items():
        print(f"  {key:<24} {value:.4f}")
    return 0


def _task_options(text: str | None) -> dict | None:
    """``--task-options``: a JSON object, or None when not given."""
    import json

    from seqil.errors import SeqilError

    if not text:
        return None
    try:
        options = json.loads(text)
    except json.JSONDecodeError as error:
        raise SeqilError(f"--task-options: not valid JSON ({error})") from None
    if not isinstance(options, dict):
        raise SeqilError("--task-options: expected a JSON object")
    return options


def _cmd_adapt(args: argparse.Namespace) -> int:
    options = _task_options(args.task_options) or {}
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from seqil.algorithms.multitask.adapt import AdaptConfig, adapt

    config = AdaptConfig(
        model=args.model, task=args.task, output_dir=args.output_dir, shots=args.shots,
        steps=args.steps, data=args.data, family=args.family, name=args.name,
        task_options=options, learner=args.learner, rounds=args.rounds, beta=args.beta,
        optimizer=args.optimizer, learning_rate=args.learning_rate,
        batch_size=args.batch_size, seed=args.seed, eval_split=args.eval_split,
        max_eval_examples=args.max_eval_examples, overwrite_output_dir=args.overwrite_output_dir,
    )  # fmt: skip
    metrics = adapt(config)
    added = ", ".join(config.added_tokens) or "none"
    print(f"\nadapted {args.model} to {args.task} on {args.shots} demonstrations "
          f"({int(metrics['train_steps'])} steps; tokens added: {added}), saved in "
          f"{args.output_dir}:")  # fmt: skip
    for key, value in metrics.items():
        print(f"  {key:<24} {value:.4f}")
    return 0


def _train_help(algo: str, config_class: type) -> str:
    """The learner's own options first, then seqil's shared ones, then the Trainer's under
    their own heading, each with its default: HfArgumentParser alone prints ~700 lines of
    TrainingArguments with the seqil options last."""
    import re
    from dataclasses import fields

    from transformers import HfArgumentParser, Seq2SeqTrainingArguments

    from seqil.algorithms.config import ImitationConfig

    helper = HfArgumentParser(config_class)
    trainer_fields = {f.name for f in fields(Seq2SeqTrainingArguments)}
    shared_fields = {f.name for f in fields(ImitationConfig)} - trainer_fields
    out = argparse.ArgumentParser(
        prog=f"seqil train --algo {algo}",
        usage=f"seqil train --algo {algo} [--config FILE] [OPTIONS]",
        description=(config_class.__doc__ or "").strip().split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        add_help=False,
    )
    own = out.add_argument_group(f"{algo} options")
    shared = out.add_argument_group("seqil options (every learner)")
    trainer = out.add_argument_group(
        "Trainer options (transformers' Seq2SeqTrainingArguments; some defaults are seqil's)"
    )
    for action in helper._actions:
        if action.dest == "help":
            continue
        if action.help:
            # argparse %-formats every help text: a plain "1 %" in a field's help would
            # crash --help (a TypeError / ValueError traceback).
            action.help = re.sub(r"%(?!\()", "%%", action.help)
        if action.dest in trainer_fields:
            trainer._group_actions.append(action)
        elif action.dest in shared_fields:
            shared._group_actions.append(action)
        else:
            own._group_actions.append(action)
    return out.format_help()


def _parse_beams(text: str) -> list[int]:
    from seqil.errors import SeqilError

    try:
        beams = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise SeqilError(f"--beams: expected comma-separated integers, got {text!r}") from None
    if not beams or min(beams) < 1:
        raise SeqilError(f"--beams: widths must be >= 1, got {text!r}")
    return beams


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from seqil.errors import SeqilError

    if args.data and args.dataset:
        raise SeqilError("give --data (a local path) or --dataset (a hub name), not both")
    beams = _parse_beams(args.beams)
    options = _task_options(args.task_options)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from transformers.utils import logging as hf_logging

    from seqil.evaluation import run_evaluation
    from seqil.evaluation.report import to_markdown

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()  # the weights' loading bar: noise above the report
    import time

    started = time.time()
    floors = None
    if args.floors:
        from pathlib import Path

        from seqil.runs import LIFELONG_FILE, MIXTURE_FILE, read_run_config
        from seqil.study.baselines import HEADLINE, measure_floors

        saved = read_run_config(args.model)
        if any((Path(args.model) / f).is_file() for f in (LIFELONG_FILE, MIXTURE_FILE)) or (
            saved.get("task") not in HEADLINE
        ):
            raise SeqilError(
                f"--floors needs a run of one of the tasks {', '.join(sorted(HEADLINE))} "
                f"(its saved task and data); {args.model} is not one"
            )
        if args.task or args.data or args.dataset or options:
            raise SeqilError("--floors scores the run's own task and data: drop the overrides")
        floors = measure_floors(args.model, split=args.split, max_examples=args.max_examples)
    report = run_evaluation(
        args.model, task=args.task, data=args.data, dataset=args.dataset, split=args.split,
        beams=beams, max_examples=args.max_examples, output=args.output,
        teacher=args.teacher, task_options=options, batch_size=args.batch_size,
        min_count=args.min_count, trust_remote_code=args.trust_remote_code, floors=floors,
    )  # fmt: skip
    print(to_markdown(report))
    if args.output:
        from pathlib import Path

        # What this evaluation wrote (a lifelong report has no plots, a family one a
        # folder per task): named as found, not as hoped.
        written = sorted(
            p.name + ("/" if p.is_dir() else "")
            for p in Path(args.output).iterdir()
            if p.stat().st_mtime >= started - 1
        )
        print(f"report written to {args.output}: {', '.join(written)}")
    else:
        print("(report printed only: add --output DIR to write report.json, report.md, "
              "predictions.jsonl and the plots)")  # fmt: skip
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from seqil.evaluation.compare import compare_reports

    names = [n.strip() for n in args.names.split(",")] if args.names else None
    print(compare_reports(args.reports, names=names, output=args.output))
    return 0


def _cmd_envs(args: argparse.Namespace) -> int:
    import gymnasium

    import seqil  # noqa: F401  (registers the environments)
    from seqil.mdp import ENVIRONMENTS

    for env_id, task in ENVIRONMENTS.items():
        env = gymnasium.make(env_id)
        obs = env.observation_space
        print(f"{env_id}  (task: {task})")
        print(f"  action space:      {env.action_space}")
        for key, space in obs.spaces.items():
            print(f"  observation {key:<8} {space}")
        env.close()
    return 0


def _cmd_data(args: argparse.Namespace) -> int:
    from seqil.errors import SeqilError
    from seqil.tasks import get_task

    if args.data and args.dataset:
        raise SeqilError("give --data (a local path) or --dataset (a hub name), not both")
    task = get_task(args.task)
    dataset = task.load(args.data or args.dataset, split=args.split)
    print(f"{args.task} / {args.split}: {len(dataset)} examples, columns {dataset.column_names}")
    for row in dataset.select(range(min(args.show, len(dataset)))):
        print(f"  source: {row['source']}")
        print(f"  target: {row['target']}")
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from seqil.errors import SeqilError
    from seqil.study import load_study, run_study

    if args.jobs is not None and args.jobs < 1:
        raise SeqilError(f"--jobs must be >= 1, got {args.jobs}")
    if args.dry_run and args.report_only:
        raise SeqilError("give --dry-run or --report-only, not both")
    if args.dry_run and args.export:
        raise SeqilError("--export needs a report: not with --dry-run")
    config = load_study(args.config, jobs=args.jobs, output_dir=args.output_dir)
    return run_study(
        config,
        dry_run=args.dry_run,
        report_only=args.report_only,
        progress=not args.no_progress,
        export=args.export,
    )


def _cmd_demo(args: argparse.Namespace) -> int:
    from seqil.cli.demo import run_training_demo

    run_training_demo(args.epochs, seed=args.seed, output_dir=args.output_dir, threads=args.threads)
    return 0


def _cmd_rollout(args: argparse.Namespace) -> int:
    from seqil.cli.demo import run_demo
    from seqil.errors import SeqilError

    if args.episodes < 1:
        raise SeqilError(f"--episodes must be >= 1, got {args.episodes}")
    tasks = [name.strip() for name in args.tasks.split(",") if name.strip()]
    run_demo(tasks, episodes=args.episodes, split=args.split, seed=args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
