"""What the reward model should read: the rendered frame, the state, or the state and the action.

Graded-expert episodes of one task (qualities 0-1, the trajectory store's frames every 5 steps at
``--image-size``) are split by episode into training and held-out halves. Segment pairs of ``--segment-frames``
frames are labelled by PEBBLE's segment-return teacher (the summed dense reward over the steps the segment spans),
and a reward model of each input is fitted to the same training labels (``train_on_labels``: to 97% training
accuracy or ``--epochs``). Each is scored on held-out pairs: all decided pairs, and the pairs in which both
segments end near the goal (``obj_to_target`` below ``--near``: there only where the goal is matters, and a pixel
model must see it). Baseline: the pixel model, the online loop's former input; each other input as the difference
against it, in the same run, over ``--seeds`` model seeds.

    python benchmarks/bench_reward_inputs.py --task handle-press --episodes 40 --seeds 0,1,2
    python benchmarks/bench_reward_inputs.py --task reach --image-size 64,128   # reach's goal is a 2 cm sphere

Writes ``benchmarks/results/reward_inputs_TASK.json``; the episodes stay in ``runs/bench_reward_inputs/TASK_SIZE``
(resumable).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rlaif  # noqa: E402,F401  (headless GL before mujoco)
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from _common import print_table, write_json  # noqa: E402


def segments(episodes, n: int, frames: int, generator: torch.Generator) -> TensorDict:
    """``n`` random segments of ``frames`` consecutive stored frames: pixels, the state and the action that reached
    each frame's step, the dense reward summed over the steps the segment spans, and the final distance."""
    out = []
    for _ in range(n):
        ep = episodes[int(torch.randint(len(episodes), (1,), generator=generator))]
        f = ep["frames"]
        start = int(torch.randint(f.shape[0] - frames + 1, (1,), generator=generator))
        idx = f["step"][start:start + frames].long()  # observation index: t = after t steps
        steps = ep["steps"]
        obs = torch.where((idx == 0).view(-1, 1), steps["observation"][0].unsqueeze(0),
                          steps["next", "observation"][(idx - 1).clamp(min=0)])
        action = torch.where((idx == 0).view(-1, 1), torch.zeros(1, 4), steps["action"][(idx - 1).clamp(min=0)])
        lo, hi = int(idx[0]), int(idx[-1])  # the steps lo+1 .. hi lead from the first frame to the last
        ret = steps["next", "env_reward"][lo:hi].sum()
        dist = steps["next", "info", "obj_to_target"][max(hi - 1, 0)].reshape(())
        out.append(TensorDict({"pixels": f["pixels"][start:start + frames], "observation": obs.float(),
                               "action": action.float(), "ret": ret.float(), "dist": dist.float()}, []))
    return torch.stack(out)


def pairs(episodes, n: int, frames: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    s0, s1 = segments(episodes, n, frames, g), segments(episodes, n, frames, g)
    pref = torch.where(s1["ret"] > s0["ret"], 1.0, torch.where(s1["ret"] < s0["ret"], 0.0, 0.5))
    return TensorDict({"segment_0": s0.exclude("ret", "dist"), "segment_1": s1.exclude("ret", "dist"),
                       "preference": pref, "dist": torch.stack([s0["dist"], s1["dist"]], 1)}, [n])


def make_model(kind: str):
    from rlaif.reward import RewardModel, RewardModelConfig

    if kind == "pixels":
        return RewardModel(RewardModelConfig(16, 128, 3))  # the online loop's pixel model
    return RewardModel(RewardModelConfig(hidden=128, depth=2, ensemble_size=3, input=kind))


def agreement(model, heldout: TensorDict, mask: torch.Tensor) -> float:
    from rlaif.reward.training import agreement as agree

    truth = heldout["preference"].clone()
    truth[~mask] = 0.5  # leave the others out (agreement scores the truth-decided pairs)
    return agree(model, heldout, truth)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="handle-press")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--image-size", default="64", help="comma-separated frame sides, one pixel row each")
    ap.add_argument("--segment-frames", type=int, default=10, help="stored frames per segment (5 steps apart)")
    ap.add_argument("--pairs", type=int, default=512)
    ap.add_argument("--heldout", type=int, default=512)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--near", type=float, default=0.05, help="obj_to_target below which a segment ends near the goal")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)
    from rlaif.envs import get_task

    try:
        get_task(args.task)
        sizes = [int(s) for s in args.image_size.split(",")]
        seeds = [int(s) for s in args.seeds.split(",")]
    except (KeyError, ValueError) as exc:
        print(f"bench_reward_inputs: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    from rlaif.collect import RecordingSettings, TrajectoryStore, collect_episodes, plan_episodes
    from rlaif.reward.online import train_on_labels

    specs = plan_episodes([args.task], args.episodes, (0.0, 0.25, 0.5, 0.75, 1.0), 0)
    data = {}
    for size in sizes:
        root = Path("runs/bench_reward_inputs") / f"{args.task}_{size}"
        collect_episodes(str(root), specs, settings=RecordingSettings("corner2", size, 5, 1), workers=1,
                         progress=True)
        eps = [ep for _, ep in sorted(TrajectoryStore(root), key=lambda x: x[0].episode_id)]
        half = len(eps) // 2
        data[size] = (pairs(eps[:half], args.pairs, args.segment_frames, 1),
                      pairs(eps[half:], args.heldout, args.segment_frames, 2))
    kinds = [f"pixels@{s}" for s in sizes] + ["state", "state_action"]
    results = {k: [] for k in kinds}
    for seed in seeds:
        for kind in kinds:
            size = int(kind.split("@")[1]) if kind.startswith("pixels") else sizes[0]
            train, held = data[size]
            torch.manual_seed(seed)
            model = make_model(kind.split("@")[0])
            optim = torch.optim.Adam(model.trainable_parameters(), lr=1e-3)
            start = time.perf_counter()
            fit = train_on_labels(model, optim, train, max_epochs=args.epochs, target_accuracy=0.97, batch_size=64,
                                  generator=torch.Generator().manual_seed(seed))
            seconds = time.perf_counter() - start
            decided = held["preference"] != 0.5
            near = decided & (held["dist"] < args.near).all(1)
            results[kind].append({"seed": seed, "fit": fit, "seconds": seconds,
                                  "heldout": agreement(model, held, decided), "heldout_pairs": int(decided.sum()),
                                  "near_goal": agreement(model, held, near), "near_goal_pairs": int(near.sum())})
            print(f"seed {seed} {kind}: held-out {results[kind][-1]['heldout']:.3f}, near the goal "
                  f"{results[kind][-1]['near_goal']:.3f} ({int(near.sum())} pairs), {seconds:.0f} s")
    base = kinds[0]

    def mean(kind, key):
        vals = [r[key] for r in results[kind] if r[key] == r[key]]
        return sum(vals) / len(vals) if vals else float("nan")

    rows, summary = [], {}
    for kind in kinds:
        summary[kind] = {"heldout": mean(kind, "heldout"), "near_goal": mean(kind, "near_goal"),
                         "heldout_minus_baseline": mean(kind, "heldout") - mean(base, "heldout"),
                         "near_goal_minus_baseline": mean(kind, "near_goal") - mean(base, "near_goal"),
                         "spread_heldout": [min(r["heldout"] for r in results[kind]),
                                            max(r["heldout"] for r in results[kind])],
                         "seconds": mean(kind, "seconds")}
        s = summary[kind]
        rows.append([kind, s["heldout"], s["heldout_minus_baseline"], s["near_goal"], s["near_goal_minus_baseline"],
                     s["seconds"]])
    print_table(["input", "held-out", "- pixels", "near goal", "- pixels", "fit s"], rows)
    write_json(args.name or f"reward_inputs_{args.task}", {
        "command": "python benchmarks/bench_reward_inputs.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "task": args.task, "baseline": base, "near": args.near, "segment_frames": args.segment_frames,
        "train_pairs": args.pairs, "heldout_pairs": args.heldout, "episodes": args.episodes,
        "summary": summary, "runs": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
