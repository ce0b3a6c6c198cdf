"""What the online refits cost and what cheaper ones lose: an online run's own labelled rounds, refitted again
round by round (warm, on every label so far, as the loop does) with each setting of the most passes and the
reward MLP's width, against the run's own setting (50 passes, width 128) in the same process.

Each setting is scored after round ``r`` on round ``r + 1``'s pairs, which the fit has not seen: the pairs the
loop asked about next, drawn from the agent's later replay and chosen by the ensemble's disagreement (so harder
than uniform pairs). The score is the agreement with the teacher's labels there; the cost is the seconds of all
refits. An online run with a state reward is needed (``rlaif train-policy --reward preference --reward-input
state``); its rounds are ``OUT/feedback/round_XXXX.safetensors``.

    python benchmarks/bench_refit_cost.py --run runs/online_design/s_ret_scale1_l2048/door-close/seed0

Writes ``benchmarks/results/refit_cost_TASK.json``.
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

from _common import print_table, write_json  # noqa: E402

SETTINGS = [(50, 128), (20, 128), (10, 128), (50, 64), (20, 64)]
"""(most passes per refit, reward MLP width): the first is the online loop's, the baseline."""


def load_rounds(run: Path) -> list:
    from rlaif.reward.online import OnlineFeedback

    files = sorted((run / "feedback").glob("round_*.safetensors"))
    if len(files) < 2:
        raise SystemExit(f"{run}/feedback: fewer than 2 labelled rounds; pass a finished online run")
    return [OnlineFeedback.load_round(f) for f in files]


def replay_fits(rounds: list, passes: int, width: int, *, config: dict, seed: int) -> dict:
    from rlaif.reward import RewardModel, RewardModelConfig
    from rlaif.reward.online import train_on_labels
    from rlaif.reward.training import agreement

    torch.manual_seed(seed)
    model = RewardModel(RewardModelConfig(hidden=width, depth=config["reward_depth"], ensemble_size=3,
                                          input=config["reward_input"]))
    optim = torch.optim.Adam(model.trainable_parameters(), lr=config["reward_lr"])
    labelled, scores, seconds, epochs = None, [], 0.0, []
    for r, new in enumerate(rounds):
        labelled = new if labelled is None else torch.cat([labelled, new])
        start = time.perf_counter()
        fit = train_on_labels(model, optim, labelled, max_epochs=passes, target_accuracy=config["reward_accuracy"],
                              batch_size=config["reward_batch"], generator=torch.Generator().manual_seed(seed * 7 + r))
        seconds += time.perf_counter() - start
        epochs.append(fit["epochs"])
        if r + 1 < len(rounds):
            nxt = rounds[r + 1]
            scores.append(agreement(model, nxt, nxt["preference"]))
    return {"passes": passes, "width": width, "next_round_agreement": sum(scores) / len(scores),
            "per_round": scores, "epochs": epochs, "fit_seconds": seconds}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="a finished online rlaif train-policy run directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = json.loads((args.run / "config.json").read_text())
    config = config.get("config", config)
    if config.get("reward") != "preference" or config.get("reward_input") == "pixels":
        raise SystemExit(f"{args.run}: not an online run with a state reward (reward {config.get('reward')!r}, input "
                         f"{config.get('reward_input')!r})")
    rounds = load_rounds(args.run)
    rows = [replay_fits(rounds, p, w, config=config, seed=args.seed) for p, w in SETTINGS]
    base = rows[0]
    for row in rows:
        row["cost_vs_baseline"] = row["fit_seconds"] / base["fit_seconds"]
        row["agreement_vs_baseline"] = row["next_round_agreement"] - base["next_round_agreement"]
    print_table(["passes", "width", "next-round agreement", "- baseline", "fit s", "x baseline"],
                [[r["passes"], r["width"], f"{r['next_round_agreement']:.3f}", f"{r['agreement_vs_baseline']:+.3f}",
                  f"{r['fit_seconds']:.0f}", f"{r['cost_vs_baseline']:.2f}"] for r in rows])
    write_json(f"refit_cost_{config['task']}", {"run": str(args.run), "task": config["task"], "rounds": len(rounds),
                     "labels": int(sum(r.shape[0] for r in rounds)), "settings": rows,
                     "command": "python benchmarks/bench_refit_cost.py " + " ".join(sys.argv[1:] if argv is None
                                                                                  else argv)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
