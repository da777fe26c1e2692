"""The ``seqil`` command line.

Sub-commands import what they need when they run, so ``seqil --help`` stays instant
(torch + transformers cost several seconds per process).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

TASKS = ("ner", "descramble", "summarize")


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="seqil",
        description="Sequence generation as imitation learning: token-level MDPs, expert "
        "oracles and learners for Hugging Face seq2seq policies.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    train = sub.add_parser(
        "train",
        help="train a policy with a learner (bc, dagger, scheduled_sampling, aggrevate)",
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

    envs = sub.add_parser("envs", help="list the gymnasium environments and their spaces")
    envs.set_defaults(func=_cmd_envs)

    demo = sub.add_parser(
        "demo",
        help="train BC and DAgger on the embedded descrambling data and compare them",
        description="The main job: behaviour cloning and DAgger trained on the embedded "
        "descrambling data (real English from CPython's documentation) at equal gradient "
        "steps; prints their dev metrics and teacher-forced / free-running errors.",
    )
    demo.add_argument("--epochs", type=float, default=40.0, help="BC epochs (= step budget)")
    demo.add_argument("--seed", type=int, default=0, help="random seed")
    demo.add_argument("--output-dir", default="runs/demo", help="where the two runs go")
    demo.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    demo.set_defaults(func=_cmd_demo)

    rollout = sub.add_parser(
        "rollout",
        help="roll the expert oracle (and a random policy) through every task's environment",
        description="Roll the expert oracle and a uniformly random allowed-action policy "
        "through each task's gymnasium environment on its embedded default data, and print "
        "the task metrics each reaches.",
    )
    rollout.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names")
    rollout.add_argument("--episodes", type=int, default=100, help="episodes per task, policy")
    rollout.add_argument("--split", default="validation", help="split to draw episodes from")
    rollout.add_argument("--seed", type=int, default=0, help="random seed")
    rollout.set_defaults(func=_cmd_rollout)

    data = sub.add_parser(
        "data",
        help="load a task's data (default, local path or hub name) and show a few examples",
    )
    data.add_argument("--task", required=True, help=f"one of {', '.join(TASKS)}")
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


# ---------------------------------------------------------------------- sub-commands
def _cmd_train(args: argparse.Namespace) -> int:
    from seqil.algorithms import get_algorithm
    from seqil.algorithms.config import parse_config

    config_class, train = get_algorithm(args.algo)
    if args.help:
        from transformers import HfArgumentParser

        helper = HfArgumentParser(config_class)
        helper.prog = f"seqil train --algo {args.algo}"
        print(helper.format_help())
        return 0
    config = parse_config(config_class, args.rest, yaml_file=args.config, algo=args.algo)
    metrics = train(config)
    print(f"\n{args.algo} on {config.task} ({config.eval_split}), saved in {config.output_dir}:")
    for key, value in metrics.items():
        print(f"  {key:<24} {value:.4f}")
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


def _cmd_demo(args: argparse.Namespace) -> int:
    from seqil.cli.demo import run_training_demo

    run_training_demo(args.epochs, seed=args.seed, output_dir=args.output_dir, threads=args.threads)
    return 0


def _cmd_rollout(args: argparse.Namespace) -> int:
    from seqil.cli.demo import run_demo

    tasks = [name.strip() for name in args.tasks.split(",") if name.strip()]
    run_demo(tasks, episodes=args.episodes, split=args.split, seed=args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
