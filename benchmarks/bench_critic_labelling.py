"""CriticGPT labelling throughput: batched KV-cached generation vs one pair at a time (the baseline), same run.

Each mode runs in a fresh subprocess so its peak resident memory is its own.
The critic is the one of ``--run`` (a ``rlaif finetune`` directory) or, by
default, a compact critic of the default sizes with random weights (throughput
depends on the sizes and the number of generated tokens, not on what the
weights say; ``min_new_tokens`` forces ``--new-tokens`` tokens in both modes).

    python benchmarks/bench_critic_labelling.py [--run runs/critic] [--pairs 32] [--batch 16]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, write_json  # noqa: E402


def _critic(run: str | None, workdir: Path):
    import rlaif  # noqa: F401
    from rlaif.critic import CompactVisionEncoder, build_compact_lm, load_compact_critic, save_compact_backbone, train_tokenizer
    from rlaif.critic.checkpoint import load_run_critic
    from rlaif.data.templates import INSTRUCTIONS, QUESTIONS

    if run:
        return load_run_critic(run)
    texts = [q.format(goal="press a button") + " " + i for q in QUESTIONS for i in INSTRUCTIONS] * 20
    tok = train_tokenizer(texts, vocab_size=1024)
    path = save_compact_backbone(workdir / "backbone", CompactVisionEncoder(), build_compact_lm(tok), tok)
    return load_compact_critic(path)


def child(args) -> None:
    import torch

    from rlaif.critic.backend import critic_prompt

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        critic = _critic(args.run, Path(tmp)).eval()
        frames = torch.randint(0, 256, (args.pairs, 2, args.frames, 3, args.size, args.size), dtype=torch.uint8)
        prompts = [critic_prompt("button-press-topdown-wall")] * args.pairs
        step = args.batch if args.mode == "batched" else 1
        critic.generate(prompts[:step], frames=frames[:step], max_new_tokens=2)  # warm-up
        start = time.perf_counter()
        n = 0
        for s in range(0, args.pairs, step):
            n += len(critic.generate(prompts[s:s + step], frames=frames[s:s + step], max_new_tokens=args.new_tokens,
                                 min_new_tokens=args.new_tokens))  # no early stop: same work in both modes
        seconds = time.perf_counter() - start
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"pairs": n, "seconds": seconds, "pairs_per_s": n / seconds, "peak_rss_mib": peak_mib}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a rlaif finetune run (default: random compact critic)")
    p.add_argument("--pairs", type=int, default=32)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--new-tokens", type=int, default=120, help="tokens per reply (the dataset's answers: ~100-130)")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--mode", choices=["batched", "single"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.mode:
        return child(args)
    results = {}
    for mode in ("single", "batched"):
        cmd = [sys.executable, __file__, "--mode", mode] + [a for a in sys.argv[1:]]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        results[mode] = json.loads(out)
    ratio = results["batched"]["pairs_per_s"] / results["single"]["pairs_per_s"]
    print_table(["mode", "pairs/s", "peak RSS MiB"],
                [[m, r["pairs_per_s"], r["peak_rss_mib"]] for m, r in results.items()])
    print(f"batched (batch {args.batch}) / one at a time: {ratio:.2f}x")
    write_json("critic_labelling", {"config": {k: v for k, v in vars(args).items() if k != "mode"},
                                    "critic": args.run or "compact default sizes, random weights",
                                    "results": results, "speedup_batched_vs_single": ratio})


if __name__ == "__main__":
    main()
