"""Env throughput: ``make_metaworld_env`` pixels vs gymnasium's ``render_mode="rgb_array"``.

Both sides step the same task with random actions and produce one 84x84 RGB
frame per step, in the same process and run. The baseline is Meta-World's
own gymnasium env (``gymnasium.make("Meta-World/MT1", render_mode="rgb_array")``)
stepped in a bare Python loop, so it pays no TorchRL overhead; ours goes
through TorchRL's ``rollout``. Also measured: a TorchRL ``ParallelEnv`` of 2
workers against 1, and 2 independent processes each with its own env (the
way ``rlaif collect --workers 2`` records) against one env (total frames/s).

    python benchmarks/bench_env.py [--task reach] [--steps 200] [--size 84]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import rlaif  # noqa: F401,E402  (GL backend before anything imports mujoco)
import gymnasium as gym  # noqa: E402
import metaworld  # noqa: F401,E402  (registers the gymnasium ids)
import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import best_rate, print_table, write_json  # noqa: E402
from torchrl.envs import ParallelEnv  # noqa: E402

from rlaif.envs import RenderConfig, make_metaworld_env  # noqa: E402


def gym_rgb_array_fps(task: str, size: int, steps: int, repeats: int) -> float:
    env = gym.make("Meta-World/MT1", env_name=f"{task}-v3", render_mode="rgb_array", camera_name="corner2",
                   width=size, height=size, seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def run() -> int:
        env.reset()
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, size=4).astype(np.float32))
            frame = env.render()
        assert frame.shape == (size, size, 3)
        return steps

    rate = best_rate(run, repeats)
    env.close()
    return rate


def rlaif_fps(task: str, size: int, steps: int, repeats: int) -> float:
    env = make_metaworld_env(task, image_size=size, seed=0)

    def run() -> int:
        td = env.rollout(steps, break_when_any_done=False)
        assert td["next", "pixels"].shape[-2:] == (size, size)
        return steps

    rate = best_rate(run, repeats)
    env.close()
    return rate


def parallel_fps(task: str, size: int, steps: int, workers: int) -> float:
    def make():
        return make_metaworld_env(task, image_size=size)

    env = ParallelEnv(workers, make, mp_start_method="spawn")
    env.set_seed(0)
    env.rollout(5)  # start the workers before timing

    def run() -> int:
        env.rollout(steps, break_when_any_done=False)
        return steps * workers

    rate = best_rate(run, 2)
    env.close()
    return rate


def _independent_worker(args) -> float:
    torch.set_num_threads(1)
    return rlaif_fps(*args)


def independent_processes_fps(task: str, size: int, steps: int, workers: int) -> float:
    """Total frames/s of ``workers`` processes each stepping its own env (how ``rlaif collect --workers`` runs)."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        return float(sum(pool.map(_independent_worker, [(task, size, steps, 2)] * workers)))


def render_ms(task: str, size: int, config: RenderConfig, frames: int = 50) -> float:
    """Milliseconds per frame of ``FrameRenderer`` alone, for one quality setting."""
    env = make_metaworld_env(task, image_size=size, seed=0, render_config=config)
    env.reset()

    def run() -> int:
        for _ in range(frames):
            env.render_frame()
        return frames

    rate = best_rate(run, 2)
    env.close()
    return 1000.0 / rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reach")
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)

    base = gym_rgb_array_fps(args.task, args.size, args.steps, args.repeats)
    ours = rlaif_fps(args.task, args.size, args.steps, args.repeats)
    p1 = parallel_fps(args.task, args.size, args.steps, 1)
    p2 = parallel_fps(args.task, args.size, args.steps, 2)
    i2 = independent_processes_fps(args.task, args.size, args.steps, 2)
    fancy = render_ms(args.task, args.size, RenderConfig(shadows=True, reflections=True, multisamples=4))
    cheap = render_ms(args.task, args.size, RenderConfig(shadows=False, reflections=False, multisamples=0))
    rows = [
        ["gymnasium rgb_array (baseline)", base, 1.0],
        ["make_metaworld_env", ours, ours / base],
        ["ParallelEnv x1 (baseline)", p1, 1.0],
        ["ParallelEnv x2", p2, p2 / p1],
        ["2 independent processes", i2, i2 / ours],
    ]
    print(f"\n{args.task}, {args.size}x{args.size} RGB, one frame per step, best of runs")
    print_table(["path", "frames/s", "ratio"], rows)
    print()
    print_table(["render only", "ms/frame", "ratio"], [["shadows+reflections+4x MSAA (baseline)", fancy, 1.0],
                                                      ["all off (CPU default)", cheap, fancy / cheap]])
    write_json("env", {
        "task": args.task, "image_size": args.size, "steps": args.steps,
        "gym_rgb_array_fps": base, "rlaif_fps": ours, "speedup_vs_gym": ours / base,
        "parallel1_fps": p1, "parallel2_fps": p2, "parallel_speedup": p2 / p1,
        "independent2_fps": i2, "independent2_speedup_vs_single": i2 / ours,
        "render_ms_all_on": fancy, "render_ms_all_off": cheap,
        "render_backend": os.environ.get("MUJOCO_GL"),
    })


if __name__ == "__main__":
    main()
