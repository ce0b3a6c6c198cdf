"""The ``rlaif`` command: one sub-command per recipe (``rlaif COMMAND --help``).

Each recipe module defines ``CONFIG`` (a dataclass of documented fields) and
``run(config)``; this parses the command line into ``CONFIG`` and runs it.
"""

from __future__ import annotations

import importlib
import sys
from typing import Sequence

from rlaif_recipes._config import InputError, parse_config

COMMANDS = {
    "collect": ("rlaif_recipes.collect", "record graded-quality Meta-World episodes into a trajectory store"),
    "dataset": ("rlaif_recipes.dataset", "build the critic's instruction dataset (collects trajectories if needed)"),
    "finetune": ("rlaif_recipes.finetune", "fine-tune the CriticGPT video critic (LoRA + projector; torchrun for DDP)"),
    "evaluate-critic": ("rlaif_recipes.evaluate_critic", "Table 1: judgement accuracy of critic checkpoints per split"),
    "evaluate-tasks": ("rlaif_recipes.evaluate_tasks", "Table 1 of a critic on Meta-World tasks of your choice it never saw"),
    "train-reward": ("rlaif_recipes.train_reward", "fit a pixel reward model to critic preferences (PEBBLE loss)"),
    "train-policy": ("rlaif_recipes.train_policy", "train DrQ-v2 (pixels) or SAC (state) with the env, sparse, reward-model or LIV reward"),
    "compare-rewards": ("rlaif_recipes.compare_rewards", "tasks x seeds x rewards (CPU: SAC on state; paper: DrQ-v2): success table and plots"),
    "pipeline": ("rlaif_recipes.pipeline", "the whole paper in one resumable run directory (--preset cpu | paper | smoke)"),
    "report": ("rlaif_recipes.report", "RUN_DIR: the HTML + markdown report of a pipeline run"),
}


def _usage() -> str:
    lines = ["usage: rlaif COMMAND [options]   (rlaif COMMAND --help for its options)", "", "commands:"]
    width = max(map(len, COMMANDS))
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"rlaif: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[command][0])
    positional = getattr(module, "POSITIONAL", None)  # e.g. `rlaif report RUN_DIR`
    if positional and rest and not rest[0].startswith("-"):
        rest = [f"--{positional}", *rest]
    config = parse_config(module.CONFIG, rest, prog=f"rlaif {command}")
    try:
        module.run(config)
    except InputError as exc:
        print(f"rlaif {command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
