"""Cost of ``RewardModelTransform`` per env step, relative to the env's own step + render.

Same task, same frame size, same run: the baseline is ``make_metaworld_env``
stepping and rendering one frame per step; the measured path appends
``RewardModelTransform(RewardModel())`` (3-member ensemble, CPU). Reports the
overhead ratio ``(t_with - t_env) / t_env``; target <= 10% at 84x84. Also for a
``SerialEnv`` of 4 (one batched model call for 4 frames).

    python benchmarks/bench_reward_transform.py [--size 84] [--steps 200]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import rlaif  # noqa: F401,E402
import torch  # noqa: E402
from _common import best_rate, print_table, write_json  # noqa: E402
from torchrl.envs import SerialEnv, TransformedEnv  # noqa: E402

from rlaif.envs import make_metaworld_env  # noqa: E402
from rlaif.reward import RewardModel, RewardModelConfig, RewardModelTransform  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reach")
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--channels", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = RewardModel(RewardModelConfig(channels=args.channels))

    def rate(env, steps):
        env.rollout(3)
        return best_rate(lambda: env.rollout(steps, break_when_any_done=False).numel(), 3)

    rows, payload = [], {}
    for label, n in (("single env", 1), ("SerialEnv x4", 4)):
        def make():
            return make_metaworld_env(args.task, image_size=args.size, seed=0)

        base = make() if n == 1 else SerialEnv(n, make)
        steps = args.steps if n == 1 else args.steps // 4
        plain = rate(base, steps)
        with_rm = rate(TransformedEnv(base, RewardModelTransform(model)), steps)
        overhead = plain / with_rm - 1.0
        rows += [[f"{label}: env step + render (baseline)", plain, 0.0], [f"{label}: + RewardModelTransform", with_rm, overhead]]
        payload[label] = {"env_fps": plain, "with_transform_fps": with_rm, "overhead": overhead}
        base.close()
    print(f"\n{args.task}, {args.size}x{args.size}, reward model: {sum(p.numel() for p in model.trainable_parameters())} "
          f"parameters in {model.config.ensemble_size} members")
    print_table(["path", "frames/s", "overhead vs baseline"], rows)
    write_json("reward_transform", {"task": args.task, "image_size": args.size, "channels": args.channels, **payload})


if __name__ == "__main__":
    main()
