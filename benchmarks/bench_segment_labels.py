"""How right is a teacher on the agent's own segments, by segment length? Read from a policy run's replay.

Online preference learning (``rlaif train-policy --reward preference``) asks the teacher about pairs of segments
drawn from the agent's replay. The critic was fine-tuned on whole graded-expert episodes, from the reset on; a
segment of half an episode (the online default, 125 of 250 env steps) starts wherever the window falls. This
benchmark draws pairs of segments of each length from one finished (or checkpointed) run's replay, with the same
frames per segment (``--frames``, the stride being ``length / frames``), asks the critic, and scores its labels
against the ground truth (the dataset's rule on the simulator's god's-eye keys, as the online rounds log it):

- agreement on the pairs the truth decides, and how many those are (the baseline row is ``--baseline``, the
  online default's length; every other row carries its ratio to it);
- agreement with the margin-0 rule (PEBBLE's scripted teacher: any difference decides) on every pair;
- by what decided the truth (success, speed, progress), and among the pairs the critic is surest of (its
  likeliest verdict's probability, both orders averaged: the top half and quarter).

    python benchmarks/bench_segment_labels.py --run RUN --critic-run CRITIC [--lengths 125,250] [--pairs 256]

``RUN``: a ``rlaif train-policy --agent sac`` output whose ``checkpoint/latest`` replay keeps the god's-eye keys and
either the frames (``--reward preference`` taught by the critic) or the simulator states (``--sim-state``, any
reward: the drawn segments are rendered from them at the run's camera and size). Prints a table; writes
``benchmarks/results/<--name>.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, write_json  # noqa: E402


def load_run_replay(run: Path, scratch: Path):
    """The replay of a SAC run's latest checkpoint (memory-mapped under ``scratch``), and the run's config. The
    replay holds the frames (a preference run whose teacher watched the video) or the simulator states
    (``--sim-state``: the segments are rendered here)."""
    from rlaif.agents.checkpoint import latest_checkpoint
    from rlaif.agents.training import make_policy_replay

    if not (run / "config.json").exists():
        raise SystemExit(f"{run}: no config.json; pass a `rlaif train-policy` output directory as --run")
    config = json.loads((run / "config.json").read_text())
    ckpt = latest_checkpoint(run / "checkpoint")
    stored = set()
    if ckpt is not None and (ckpt / "replay" / "stream_0.safetensors").exists():
        from safetensors import safe_open

        with safe_open(str(ckpt / "replay" / "stream_0.safetensors"), "pt") as f:
            stored = set(f.keys())
    states, framed = "sim_state" in stored, "pixels" in stored
    if ckpt is None or config.get("agent") != "sac" or not (states or framed):
        raise SystemExit(f"{run}: need a `rlaif train-policy --agent sac` run with a checkpoint whose replay keeps "
                         "the frames (--reward preference taught by the critic) or the simulator states "
                         f"(--sim-state); found agent={config.get('agent')!r}, reward={config.get('reward')!r}, "
                         f"teacher={config.get('teacher')!r}, sim_state={states}, checkpoint={ckpt}")
    meta = json.loads((ckpt / "replay" / "replay.json").read_text())
    replay = make_policy_replay("sac", meta["capacity"], streams=meta["streams"], frames=framed, sim_state=states,
                                scratch=scratch)
    replay.loads(ckpt / "replay")
    return replay, config


def draw(replay, n: int, length: int, frames: int, action_repeat: int, seed: int, renderer=None):
    """``n`` pairs of ``length``-step segments seen as ``frames`` frames (rendered from the stored simulator
    states by ``renderer``, a :class:`~rlaif.envs.StateRenderer`, when the replay keeps no frames)."""
    from rlaif.reward.online import draw_segment_pairs

    if length % frames:
        raise SystemExit(f"segment length {length} is not a multiple of --frames {frames}")
    pairs = draw_segment_pairs(replay, n, length, stride=length // frames, keys=None if renderer is None else
                               ["sim_state"], generator=torch.Generator().manual_seed(seed),
                               env_reward_scale=1.0 / action_repeat)
    if renderer is not None:
        for seg in ("segment_0", "segment_1"):
            pairs.set((seg, "pixels"), renderer(pairs.get((seg, "sim_state"))), inplace=False)
    return pairs


def reasons(pairs) -> list[str]:
    from rlaif.data.outcome import PreferenceRule, compare_outcomes, segment_outcome

    out = []
    for i in range(pairs.shape[0]):
        a, b = segment_outcome(pairs["segment_0"][i]), segment_outcome(pairs["segment_1"][i])
        out.append(compare_outcomes(a, b, PreferenceRule()).reason)
    return out


def score(label: torch.Tensor, truth: torch.Tensor) -> tuple[float, int]:
    keep = (truth != 0.5) & (label != 0.5) & ~torch.isnan(label)
    decided = int((truth != 0.5).sum())
    if not decided:
        return float("nan"), 0
    right = ((label == truth) & keep).sum()
    return float(right) / decided, decided  # a tie or abstention on a decided pair counts as wrong


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path)
    p.add_argument("--critic-run", required=True)
    p.add_argument("--critic-verdict", default="direct")
    p.add_argument("--no-swap", action="store_true", help="judge one order only (default: both, as the runs do)")
    p.add_argument("--lengths", default="125,250", help="segment lengths in env steps (the replay's rows)")
    p.add_argument("--baseline", type=int, default=125)
    p.add_argument("--frames", type=int, default=25)
    p.add_argument("--pairs", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--name", default="segment_labels")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    lengths = [int(x) for x in args.lengths.split(",")]
    if args.baseline not in lengths:
        raise SystemExit(f"--baseline {args.baseline} must be one of --lengths {lengths}")

    from rlaif.critic.backend import likeliest_preference
    from rlaif.reward.labeller import make_teacher

    scratch = tempfile.TemporaryDirectory(prefix="bench_segment_labels_")
    replay, config = load_run_replay(args.run, Path(scratch.name))
    task = config["task"]
    renderer = None
    if replay.frame_key is None:  # a state-only run: its segments are rendered from the stored simulator states
        from rlaif.envs import StateRenderer

        renderer = StateRenderer(task, camera=config["camera"], image_size=config["image_size"])
    critic = make_teacher("criticgpt", task=task, critic_run=args.critic_run, critic_verdict=args.critic_verdict,
                          critic_swap=not args.no_swap, batch_size=16)
    truth_rule = make_teacher("oracle", task=task)
    margin0 = make_teacher("oracle", task=task, oracle_margin=0.0)
    rows = {}
    for length in lengths:
        pairs = draw(replay, args.pairs, length, args.frames, config["action_repeat"], args.seed, renderer)
        truth = truth_rule(pairs.clone())["preference"]
        exact = margin0(pairs.clone())["preference"]
        start = time.perf_counter()
        _, dist = critic.backend.distribution(pairs)
        seconds = time.perf_counter() - start
        label = torch.tensor([float("nan") if bool(torch.isnan(r).any()) else likeliest_preference(r) for r in dist])
        confidence = dist.nan_to_num(0.0).amax(-1)
        by_confidence = {}
        for q in (0.0, 0.5, 0.75):  # the most confident (1 - q) of the pairs
            cut = float(torch.quantile(confidence, q))
            m = confidence >= cut
            a, d = score(label[m], truth[m])
            by_confidence[f"top_{round((1 - q) * 100)}pct"] = {"min_confidence": cut, "pairs": int(m.sum()),
                                                              "agreement": a, "decided": d}
        agree, decided = score(label, truth)
        agree0, decided0 = score(label, exact)
        why = reasons(pairs)
        by_reason = {}
        for r in sorted(set(why)):
            m = torch.tensor([w == r for w in why])
            a, d = score(label[m], truth[m])
            by_reason[r] = {"pairs": int(m.sum()), "agreement": a, "decided": d,
                            "critic_ties": int((label[m] == 0.5).sum())}
        rows[length] = {"length": length, "stride": length // args.frames, "pairs": args.pairs,
                        "truth_decided": decided, "agreement": agree,
                        "margin0_decided": decided0, "agreement_margin0": agree0,
                        "critic_ties": int((label == 0.5).sum()), "by_reason": by_reason,
                        "by_confidence": by_confidence,
                        "seconds_per_label": seconds / args.pairs}
    base = rows[args.baseline]["agreement"]
    for r in rows.values():
        r["agreement_ratio"] = r["agreement"] / base if base == base and base else float("nan")
    print_table(["segment", "truth decided", "critic right (decided)", "/ baseline", "margin-0 decided",
                 "right (margin 0)", "critic ties", "s/label"],
                [[r["length"], r["truth_decided"], r["agreement"], r["agreement_ratio"], r["margin0_decided"],
                  r["agreement_margin0"], r["critic_ties"], r["seconds_per_label"]] for r in rows.values()])
    for r in rows.values():
        print(r["length"], {k: (v["pairs"], round(v["agreement"], 2) if v["agreement"] == v["agreement"] else None)
                            for k, v in r["by_reason"].items()},
              {k: (v["decided"], round(v["agreement"], 2), round(v["min_confidence"], 3))
               for k, v in r["by_confidence"].items()})
    write_json(args.name, {
        "config": {"run": str(args.run), "task": task, "critic_run": args.critic_run,
                   "critic_verdict": args.critic_verdict, "swap": not args.no_swap, "frames": args.frames,
                   "pairs": args.pairs, "seed": args.seed, "baseline": args.baseline,
                   "run_frames": config.get("frames")},
        "results": list(rows.values())})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
