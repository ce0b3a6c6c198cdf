"""How well the online refit matches its teacher: a policy run's replay, PEBBLE's segment-return teacher, and the
reward model's held-out agreement with that teacher after a refit of each setting, against the online loop's
first setting (10 passes at lr 0.001, batch 128) in the same run.

Segment pairs of ``--segment`` steps are drawn from the replay of a finished ``rlaif train-policy`` run
(its last checkpoint), ``--pairs`` labelled for training and ``--heldout`` for scoring; a fresh state-action
reward model (the online loop's MLP) is fitted to the training labels with each setting of passes, learning
rate and batch (``train_on_labels``: until 97% training accuracy or the passes). The teacher decides every pair
that differs, so the agreement is over (nearly) all pairs.

    python benchmarks/bench_reward_fit.py --run runs/online_design/env/handle-press/seed0

Writes ``benchmarks/results/reward_fit_TASK.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rlaif  # noqa: E402,F401
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from _common import print_table, write_json  # noqa: E402

SETTINGS = [(10, 1e-3, 128), (50, 1e-3, 128), (100, 1e-3, 128), (50, 3e-3, 64)]
"""(passes, learning rate, batch): the first is the baseline."""


def load_replay(run: Path):
    """The replay of ``run``'s last checkpoint as a state-only :class:`~rlaif.agents.FrameReplay`."""
    from safetensors.torch import load_file

    from rlaif.agents.replay import FrameReplay

    stream = run / "checkpoint" / "latest" / "replay" / "stream_0.safetensors"
    if not stream.exists():
        raise FileNotFoundError(f"{run} has no checkpointed replay ({stream}); pass a train-policy run directory")
    flat = load_file(str(stream))
    rows = TensorDict(batch_size=[next(iter(flat.values())).shape[0]])
    for k, v in flat.items():
        if k.split("/")[0] != "pixels":
            rows.set(tuple(k.split("/")), v)
    rb = FrameReplay(rows.shape[0] + 16, frame_key=None, obs_keys=("observation",), stack=1, n_step=1)
    rb.extend(rows)
    return rb


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a finished rlaif train-policy run directory")
    ap.add_argument("--segment", type=int, default=25, help="env steps per segment")
    ap.add_argument("--pairs", type=int, default=512)
    ap.add_argument("--heldout", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    try:
        config = json.loads((args.run / "config.json").read_text())
        rb = load_replay(args.run)
    except (FileNotFoundError, OSError, ValueError) as exc:
        print(f"bench_reward_fit: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    from rlaif.reward import CriticLabeller, ReturnBackend, RewardModel, RewardModelConfig
    from rlaif.reward.online import draw_segment_pairs, train_on_labels
    from rlaif.reward.training import agreement

    teacher = CriticLabeller(ReturnBackend(), pixels_key="observation")

    def draw(n, seed):
        p = draw_segment_pairs(rb, n, args.segment, stride=1, generator=torch.Generator().manual_seed(seed),
                               env_reward_scale=1.0 / config.get("action_repeat", 2), keys=["observation", "action"])
        p["preference"] = teacher(p.clone())["preference"]
        return p

    train, held = draw(args.pairs, args.seed * 2 + 1), draw(args.heldout, args.seed * 2 + 2)
    rows, records = [], []
    for passes, lr, batch in SETTINGS:
        torch.manual_seed(args.seed)
        model = RewardModel(RewardModelConfig(hidden=128, depth=2, ensemble_size=3, input="state_action"))
        optim = torch.optim.Adam(model.trainable_parameters(), lr=lr)
        start = time.perf_counter()
        fit = train_on_labels(model, optim, train, max_epochs=passes, target_accuracy=0.97, batch_size=batch,
                              generator=torch.Generator().manual_seed(args.seed))
        seconds = time.perf_counter() - start
        score = agreement(model, held, held["preference"])
        records.append({"passes": passes, "lr": lr, "batch": batch, "fit": fit, "heldout_teacher_agreement": score,
                        "seconds": seconds})
        rows.append([passes, f"{lr:g}", batch, fit["epochs"], fit["train_accuracy"], score,
                     score - records[0]["heldout_teacher_agreement"], seconds])
    print_table(["passes", "lr", "batch", "epochs run", "train acc", "held-out", "- baseline", "s"], rows)
    write_json(f"reward_fit_{config['task']}", {
        "command": "python benchmarks/bench_reward_fit.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "run": str(args.run), "task": config["task"], "replay_rows": len(rb), "segment": args.segment,
        "train_pairs": args.pairs, "heldout_pairs": args.heldout,
        "ties": float((train["preference"] == 0.5).float().mean()), "baseline": records[0], "settings": records})
    return 0


if __name__ == "__main__":
    sys.exit(main())
