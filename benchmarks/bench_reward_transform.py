"""Cost of ``RewardModelTransform`` per env step, relative to the env's own step + render.

Same task, same frame size, same run: the baseline is ``make_metaworld_env``
stepping and rendering one frame per step; the measured path appends
``RewardModelTransform(RewardModel())`` (3-member ensemble, CPU). Reports the
overhead ratio ``(t_with - t_env) / t_env``; target <= 10% at 84x84. Also for
a ``SerialEnv`` of 4 (one batched model call for 4 frames).

The render (OSMesa, on the CPU) dominates a step and its time swings with the
load of a shared machine by more than the transform costs, so the main figure
is paired: the plain env and the transformed env (wrapping the same env) take
alternate steps, and the medians of their per-step times are compared. The
older measure, whole rollouts interleaved ``--repeats`` times (best of each), is
reported beside it. The paired run also steps a third env, the transform on
the old path (a TensorDict per step and the vmapped members), as the named
baseline for the speed-up.

A second table times the model call alone on the env's frames: the fused
inference path the transform uses (``RewardModel.predict``) against the
vmapped per-member path (``RewardModel.vmapped_members(...).mean(0)``, what the
transform ran before), as a share of the env's step + render.

    python benchmarks/bench_reward_transform.py [--size 84] [--steps 200] [--paired-steps 600] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import rlaif  # noqa: F401,E402
import torch  # noqa: E402
from _common import print_table, write_json  # noqa: E402
from tensordict.nn import TensorDictModuleBase  # noqa: E402
from torchrl.envs import SerialEnv, TransformedEnv  # noqa: E402

from rlaif.envs import make_metaworld_env  # noqa: E402
from rlaif.reward import RewardModel, RewardModelConfig, RewardModelTransform  # noqa: E402


def _seconds_per_call(fn, calls: int, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


class _VmappedPath(TensorDictModuleBase):
    """The transform's path before the fused one (a TensorDict per step, vmapped members): the named baseline."""

    def __init__(self, model: RewardModel) -> None:
        super().__init__()
        self.model, self.in_keys, self.out_keys = model, [model.in_key], [model.out_key]

    def forward(self, tensordict):
        return tensordict.set(self.out_keys[0], self.model.vmapped_members(tensordict.get(self.in_keys[0])).mean(0))


def _paired_step_seconds(envs: dict, steps: int) -> dict:
    """Median seconds per step of each env in ``envs``, stepping them in turn (so all see the same load)."""
    times = {name: [] for name in envs}
    tds = {name: env.reset() for name, env in envs.items()}
    for _ in range(steps):
        for name, env in envs.items():
            td = env.rand_action(tds[name])
            start = time.perf_counter()
            _, tds[name] = env.step_and_maybe_reset(td)
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reach")
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--paired-steps", type=int, default=600, help="alternate steps for the paired measure")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--channels", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = RewardModel(RewardModelConfig(channels=args.channels))

    rows, model_rows, payload = [], [], {}
    for label, n in (("single env", 1), ("SerialEnv x4", 4)):
        def make():
            return make_metaworld_env(args.task, image_size=args.size, seed=0)

        base = make() if n == 1 else SerialEnv(n, make)
        transformed = TransformedEnv(base, RewardModelTransform(model))
        steps = args.steps if n == 1 else args.steps // 4
        frames = steps * n
        best = {"plain": float("inf"), "with": float("inf")}
        for env in (base, transformed):
            env.rollout(3)
        for _ in range(args.repeats):  # interleaved, so both see the same load
            for name, env in (("plain", base), ("with", transformed)):
                start = time.perf_counter()
                env.rollout(steps, break_when_any_done=False)
                best[name] = min(best[name], (time.perf_counter() - start) / frames)
        plain, with_rm = 1.0 / best["plain"], 1.0 / best["with"]
        rollout_overhead = plain / with_rm - 1.0
        old_path = TransformedEnv(base, RewardModelTransform(_VmappedPath(model)))
        paired = _paired_step_seconds({"plain": base, "with": transformed, "old": old_path}, args.paired_steps // n)
        t_plain, t_with, t_old = paired["plain"], paired["with"], paired["old"]
        overhead, old_overhead = t_with / t_plain - 1.0, t_old / t_plain - 1.0
        rows += [[f"{label}: env step + render (baseline)", n / t_plain, 0.0, plain, 0.0],
                 [f"{label}: + RewardModelTransform", n / t_with, overhead, with_rm, rollout_overhead],
                 [f"{label}: + transform, old vmapped path", n / t_old, old_overhead, "-", "-"]]

        pixels = base.rollout(2)["next", "pixels"][-1]  # one step's frames, [n, 3, H, W] or [3, H, W]
        pixels = pixels.reshape(-1, *pixels.shape[-3:])
        calls = max(50, steps)
        with torch.no_grad():
            fused = _seconds_per_call(lambda: model.predict(pixels), calls, args.repeats) / n
            vmapped = _seconds_per_call(lambda: model.vmapped_members(pixels).mean(0), calls, args.repeats) / n
        env_step = t_plain / n
        model_rows += [[f"{label}: RewardModel.predict (fused, used)", fused * 1e3, fused / env_step],
                       [f"{label}: RewardModel.vmapped_members().mean(0)", vmapped * 1e3, vmapped / env_step]]
        payload[label] = {"env_fps": n / t_plain, "with_transform_fps": n / t_with, "overhead": overhead,
                          "rollout_env_fps": plain, "rollout_with_transform_fps": with_rm,
                          "rollout_overhead": rollout_overhead,
                          "old_path_fps": n / t_old, "old_path_overhead": old_overhead,
                          "model_ms_per_frame_fused": fused * 1e3, "model_ms_per_frame_vmapped": vmapped * 1e3,
                          "model_share_of_env_step_fused": fused / env_step,
                          "model_share_of_env_step_vmapped": vmapped / env_step}
        base.close()
    print(f"\n{args.task}, {args.size}x{args.size}, reward model: {sum(p.numel() for p in model.trainable_parameters())} "
          f"parameters in {model.config.ensemble_size} members; best of {args.repeats} interleaved repeats")
    print_table(["path", "frames/s (paired median)", "overhead", "frames/s (rollouts, best)", "overhead"], rows)
    print()
    print_table(["model call on the env's frames", "ms per frame", "share of env step + render"], model_rows)
    write_json("reward_transform", {"task": args.task, "image_size": args.size, "channels": args.channels,
                                    "steps": args.steps, "paired_steps": args.paired_steps, "repeats": args.repeats,
                                    "overhead_measure": "paired median per-step time (see the module docstring)",
                                    **payload})


if __name__ == "__main__":
    main()
