"""How precisely an online reward model orders the agent's experience near success, per design of the loop.

A finished online run's replay (``checkpoint/latest/replay``: every transition the agent made, in order) is
replayed as the experience stream of the loop's rounds: at each round's env step the candidates are drawn from the
rows written so far (or only the latest ``window`` of them), chosen as the design chooses, labelled by PEBBLE's
scripted teacher (the larger summed dense reward, ties at exactly equal sums) and fitted, warm, on every label so
far, as ``rlaif train-policy --reward preference`` does. Every design sees the same stream, so what differs is
what it asks about and how it fits. After the last round each is scored on the last third of the run, where the
agent is near the task (held-out pairs, never labelled):

- ``agreement``: with the teacher, on every decided pair;
- ``near_agreement``: on the decided pairs whose two segments both have a summed dense reward in the top quarter
  of the drawn segments' (the fine ordering close to success that a policy climbs last);
- ``near_spearman``: the rank correlation of the learnt per-step reward with the dense one over the steps in
  the top quarter of those below the dense reward's top value (which is flat once a task is solved: no order
  there), ``spearman`` over every step;
- ``pearson``: the linear correlation over every step (how close the learnt reward's shape is to the dense one's,
  which a policy's trade-offs depend on; ``map`` the learnt reward's mean in each tenth of the dense reward);
- ``reward_std``: the learnt reward's standard deviation per step over the whole stream (the spread an agent
  gets at ``--reward-scale 1``; ``dense_std`` the dense reward's per Meta-World step), which sets how it weighs
  against SAC's entropy bonus;
- ``saturated``: the share of those top-quarter steps where the ensemble members' tanh output is above 0.95
  (where the bound flattens the reward).

The run's own design is the baseline, in the same process. The policy of the run produced the stream, so this
ranks reward models on one agent's experience; it does not replace a policy run.

    python benchmarks/bench_reward_precision.py --runs 'runs/online_design/s_ret_scale1_l2048_a0/door-close/seed{seed}' \
        --seeds 0,1,2,3,4 --designs run,soft10

Writes ``benchmarks/results/reward_precision_TASK.json``.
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

DESIGNS = {
    "run": {},
    "recent": {"window": 2500},
    "entropy": {"selection": "entropy"},
    "labels_x2": {"pairs_factor": 2},
    "wide": {"hidden": 256, "depth": 3},
    "soft10": {"temperature": 10.0},
}
"""Each design's change from the run's own (``run``): ``window`` candidates only from the latest rows (2,500 env
steps: the last 10 episodes of 250; train-policy's ``--feedback-window 5000`` at action repeat 2), ``selection`` B-Pref's rule, ``pairs_factor`` times the labels each round,
``hidden`` / ``depth`` the reward MLP (PEBBLE's 3 x 256)."""


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    ra, rb = a.argsort().argsort().double(), b.argsort().argsort().double()
    return float(torch.corrcoef(torch.stack([ra, rb]))[0, 1])


def load_run(run: Path) -> tuple[dict, list[dict], TensorDict]:
    from safetensors.torch import load_file

    metrics = json.loads((run / "metrics.json").read_text())
    config = metrics["config"]
    if config.get("reward") != "preference" or config.get("reward_input") == "pixels":
        raise SystemExit(f"{run}: not a finished online run with a state reward")
    path = run / "checkpoint" / "latest" / "replay"
    if json.loads((path / "replay.json").read_text())["streams"] != 1:
        raise SystemExit(f"{path}: a replay of several env workers; pass a run with --workers 1")
    flat = load_file(str(path / "stream_0.safetensors"))
    rows = TensorDict({tuple(k.split("/")): v for k, v in flat.items()}, batch_size=[flat["index"].shape[0]])
    rows = rows[rows["index"].argsort()]  # in the order they were written
    return config, metrics["feedback"]["rounds"], rows


def replay_of(rows: TensorDict, capacity: int):
    """A state replay holding the latest ``capacity`` of ``rows``."""
    from rlaif.agents.replay import FrameReplay

    rb = FrameReplay(max(capacity, 8), frame_key=None, obs_keys=("observation",), stack=1, n_step=1)
    rb.extend(rows.exclude("index"))
    return rb


def simulate(config: dict, rounds: list[dict], rows: TensorDict, design: dict, *, passes: int, seed: int,
             heldout: int) -> dict:
    from rlaif.reward import RewardModel, RewardModelConfig
    from rlaif.reward.labeller import ReturnBackend
    from rlaif.reward.online import draw_segment_pairs, select_pairs, train_on_labels
    from rlaif.reward.training import agreement

    torch.manual_seed(seed)
    model = RewardModel(RewardModelConfig(hidden=design.get("hidden", config["reward_hidden"]),
                                          depth=design.get("depth", config["reward_depth"]), ensemble_size=3,
                                          input=config["reward_input"]))
    optim = torch.optim.Adam(model.trainable_parameters(), lr=config["reward_lr"])
    teacher, seg, scale = ReturnBackend(temperature=design.get("temperature")), config["segment"], 1.0 / config["action_repeat"]
    hard = ReturnBackend()
    keys = list(dict.fromkeys(model.in_keys))

    def labels(pairs, by=teacher):
        return torch.tensor([lab.preference for lab in by.label(pairs, [""] * pairs.shape[0],
                                                                ("segment_0", "segment_1"), None)])

    labelled, start, epochs = None, time.perf_counter(), []
    for r, rec in enumerate(rounds):
        written = rows[:rec["step"]]
        rb = replay_of(written, written.shape[0])
        gen = torch.Generator().manual_seed(seed * 100_003 + r)
        n = rec["queried"] * design.get("pairs_factor", 1)
        selection = "uniform" if r == 0 else design.get("selection", config["selection"])
        pool = n if selection == "uniform" else 4 * n
        candidates = draw_segment_pairs(rb, pool, seg, stride=1, generator=gen, env_reward_scale=scale, keys=keys,
                                        window=design.get("window"))
        chosen = candidates[select_pairs(model, candidates, n, selection)]
        new = TensorDict(batch_size=[chosen.shape[0]])
        for s in ("segment_0", "segment_1"):
            for k in model.in_keys:
                new.set((s, k), chosen.get((s, k)))
        new.set("preference", labels(chosen))
        labelled = new if labelled is None else torch.cat([labelled, new])
        fit = train_on_labels(model, optim, labelled, max_epochs=passes, target_accuracy=config["reward_accuracy"],
                              batch_size=config["reward_batch"], generator=torch.Generator().manual_seed(seed * 7 + r))
        epochs.append(fit["epochs"])
    seconds = time.perf_counter() - start

    with torch.no_grad():
        spread = float(model.predict(model.input_of(rows.select("observation"))).std())
    # scored on the last third of the run: held-out pairs and every step
    late = rows[2 * rows.shape[0] // 3:]
    pairs = draw_segment_pairs(replay_of(late, late.shape[0]), heldout, seg, stride=1, env_reward_scale=scale,
                               generator=torch.Generator().manual_seed(10_000_019 + seed), keys=keys)
    truth = labels(pairs, hard)
    ret = torch.stack([pairs.get((s, "next", "env_reward")).reshape(heldout, -1).sum(1)
                       for s in ("segment_0", "segment_1")], 1)
    below = ret < ret.max() - 1e-3  # segments at the top value (solved throughout) have no order among them
    near = (ret >= ret[below].quantile(0.75)).all(1) if bool(below.any()) else torch.zeros(heldout, dtype=torch.bool)
    dense = late["env_reward"].reshape(-1)
    with torch.no_grad():
        x = model.input_of(late.select("observation"))
        learnt = model.predict(x).reshape(-1)
        members = model.fast_members(x).squeeze(-1)  # [E, N]
    below = dense < dense.max() - 1e-3  # the task's top value (e.g. 10 once solved) is flat: no order there
    top = below & (dense >= dense[below].quantile(0.75)) if bool(below.any()) else below
    bands = torch.quantile(dense, torch.linspace(0, 1, 11))
    band = torch.bucketize(dense, bands[1:-1])
    return {"labels": int(labelled.shape[0]), "epochs": epochs, "fit_seconds": seconds,
            "agreement": agreement(model, pairs, truth), "heldout_decided": int((truth != 0.5).sum()),
            "near_agreement": agreement(model, pairs[near], truth[near]) if bool(near.any()) else float("nan"),
            "near_pairs": int(near.sum()), "spearman": spearman(learnt, dense),
            "near_spearman": spearman(learnt[top], dense[top]) if int(top.sum()) > 2 else float("nan"),
            "saturated": float((members[:, top] > 0.95).float().mean()) if bool(top.any()) else float("nan"),
            "pearson": float(torch.corrcoef(torch.stack([learnt, dense]))[0, 1]),
            "reward_std": spread, "dense_std": float(rows["env_reward"].std() * scale),
            "map": {"dense": [float(dense[band == b].mean()) for b in range(10) if (band == b).any()],
                    "learnt": [float(learnt[band == b].mean()) for b in range(10) if (band == b).any()]}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", required=True, help="finished online runs with a state reward, '{seed}' for the seed")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--designs", default=",".join(DESIGNS), help=f"of {', '.join(DESIGNS)}")
    ap.add_argument("--passes", type=int, default=10,
                    help="most passes over the labels per refit, every design (10 lose nothing measurable against "
                         "50 on the next round's pairs at a fifth of the cost, E47)")
    ap.add_argument("--heldout", type=int, default=4096, help="held-out pairs from the last third of each run")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out-name", default=None, help="result file name (default: reward_precision_TASK)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    designs = args.designs.split(",")
    unknown = [d for d in designs if d not in DESIGNS]
    if unknown:
        raise SystemExit(f"unknown design(s) {', '.join(unknown)}; choose from {', '.join(DESIGNS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    runs = [Path(args.runs.format(seed=s)) for s in seeds]
    missing = [str(r) for r in runs if not (r / "metrics.json").is_file()]
    if missing:
        raise SystemExit(f"not finished runs (no metrics.json): {', '.join(missing)}")
    out_name = args.out_name
    results = []
    for seed, run in zip(seeds, runs):
        config, rounds, rows = load_run(run)
        out_name = out_name or f"reward_precision_{config['task']}"
        for name in designs:
            row = {"seed": seed, "design": name, **simulate(config, rounds, rows, DESIGNS[name], passes=args.passes,
                                                           seed=seed, heldout=args.heldout)}
            results.append(row)
            print(json.dumps({k: v for k, v in row.items() if k not in ("epochs", "map")}), flush=True)
    keys = ["agreement", "near_agreement", "near_spearman", "spearman", "pearson", "reward_std", "saturated",
            "fit_seconds"]
    summary = []
    for name in designs:
        rows = [r for r in results if r["design"] == name]
        summary.append({"design": name, **{k: sum(r[k] for r in rows) / len(rows) for k in keys},
                        **{f"{k}_range": [min(r[k] for r in rows), max(r[k] for r in rows)] for k in keys[:3]}})
    print_table(["design", "agreement", "near agreement [range]", "near spearman", "spearman", "pearson", "reward std",
                 "saturated", "fit s"],
                [[s["design"], f"{s['agreement']:.3f}",
                  f"{s['near_agreement']:.3f} [{s['near_agreement_range'][0]:.3f}, {s['near_agreement_range'][1]:.3f}]",
                  f"{s['near_spearman']:.3f}", f"{s['spearman']:.3f}", f"{s['pearson']:.3f}", f"{s['reward_std']:.3f}",
                  f"{s['saturated']:.2f}",
                  f"{s['fit_seconds']:.0f}"] for s in summary])
    write_json(out_name, {"task": config["task"], "seeds": seeds, "passes": args.passes, "designs": DESIGNS,
                          "summary": summary, "runs": results,
                          "command": "python benchmarks/bench_reward_precision.py "
                                     + " ".join(sys.argv[1:] if argv is None else argv)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
