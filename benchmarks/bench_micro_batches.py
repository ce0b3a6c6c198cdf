"""Fine-tuning step time: length-grouped micro-batches cut to their own length, against the whole batch's padding.

    python benchmarks/bench_micro_batches.py RUN DATASET [--batches 6] [--binary-share 1]

RUN is a ``rlaif finetune`` run (its critic is timed, in training mode), DATASET its instruction dataset. The
batches are the first ones of epoch 0 as :func:`~rlaif.critic.training.finetune_critic` draws them (critiques
and, with ``--binary-share``, binary judgements mixed). Baseline: the same rows in micro-batches of the drawn
order, every one padded to the batch's longest row (the loop before length grouping). The two are timed in turn
on each batch (forward + backward of every micro-batch), so both see the same load. Writes
``benchmarks/results/micro_batches.json``.
"""

from __future__ import annotations

import argparse
import time

import torch

from _common import print_table, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run")
    parser.add_argument("dataset")
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--micro-batch", type=int, default=8)
    parser.add_argument("--binary-share", type=float, default=1.0)
    args = parser.parse_args()
    from rlaif.critic.checkpoint import load_run_critic
    from rlaif.critic.data import binary_examples, encode_split, epoch_batches, split_text, take
    from rlaif.critic.training import micro_batches
    from rlaif.data.dataset import InstructionDataset

    torch.set_num_threads(1)
    critic = load_run_critic(args.run).train()
    train = InstructionDataset(args.dataset, "train", check_videos=False)
    prompts, answers = split_text(train)
    sample_of = list(range(len(prompts)))
    if args.binary_share:
        picked, bp, ba = binary_examples(train, args.binary_share, seed=0)
        prompts, answers, sample_of = prompts + bp, answers + ba, sample_of + picked
    features = encode_split(critic, train, progress=False)
    batches = epoch_batches(len(prompts), args.batch_size, seed=0, epoch=0, drop_last=True)[:args.batches]
    seconds = {"padded to the batch (baseline)": 0.0, "length-grouped, cut": 0.0}
    positions = {k: 0 for k in seconds}
    for k, batch in enumerate(batches):
        enc = critic.tokenize(take(prompts, batch), take(answers, batch))
        feats = features[[sample_of[j] for j in batch]]
        full = enc["input_ids"].shape[1]
        plans = {"padded to the batch (baseline)": [(list(range(s, min(s + args.micro_batch, len(batch)))), full)
                                                    for s in range(0, len(batch), args.micro_batch)],
                 "length-grouped, cut": micro_batches(enc["attention_mask"], args.micro_batch)}
        for name in (list(plans) if k % 2 == 0 else list(plans)[::-1]):
            start = time.perf_counter()
            for rows, length in plans[name]:
                loss, _ = critic(enc["input_ids"][rows, :length], enc["attention_mask"][rows, :length],
                                 enc["labels"][rows, :length], feats[rows])
                loss.backward()
            seconds[name] += time.perf_counter() - start
            positions[name] += sum(len(rows) * length for rows, length in plans[name])
            critic.zero_grad(set_to_none=True)
    base = seconds["padded to the batch (baseline)"]
    rows = [[name, s / len(batches), s / base, positions[name] / len(batches)] for name, s in seconds.items()]
    print_table(["micro-batches", "s / step", "x baseline", "token positions / step"], rows)
    write_json("micro_batches", {"run": args.run, "dataset": args.dataset, "batches": len(batches),
                                   "binary_share": args.binary_share,
                                   "seconds_per_step": {k: v / len(batches) for k, v in seconds.items()},
                                   "ratio": seconds["length-grouped, cut"] / base,
                                   "token_positions_per_step": {k: v / len(batches) for k, v in positions.items()}})


if __name__ == "__main__":
    main()
