"""Is a run's policy worse when read deterministically than when it acts as it trained? Reloads the final agents of
finished state-SAC runs (``rlaif train-policy`` / ``compare-rewards`` / ``benchmarks/online_design.sh`` run
directories with a checkpoint) and evaluates each on the same episodes twice: deterministically (``tanh(loc)``,
the comparison's protocol, :func:`rlaif.eval.evaluate_policy`) and sampling its actions (the policy SAC optimised
and the one that filled the replay). Beside them, from the run's own replay: the share of episodes in the last
third of training that succeeded at some step.

A wide policy (high entropy) can succeed when sampled and miss when read at its mean: the dense reward's row is the
baseline in the same run (its policy narrows).

    python benchmarks/bench_eval_mode.py --runs ROOT/{row}/TASK/seed{seed} --rows env,oracle-online \\
        --seeds 0,1,2,3,4 [--episodes 50] [--out-name eval_mode_TASK]

``--runs`` is a pattern with ``{row}`` and ``{seed}``. Prints a table; writes ``benchmarks/results/<out-name>.json``.
About 80 s per run on one core (50 episodes each way, no rendering). The deterministic reading repeats exactly (the
episodes are the evaluation env's seeds); the sampled one is one draw of the policy's noise.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, write_json  # noqa: E402


def load_final_agent(run: Path):
    """The run's config, its policy env settings and its agent as the last checkpoint left it."""
    from rlaif_recipes.train_policy import TrainPolicyConfig, agent_for, env_config
    from rlaif.agents.checkpoint import _load_tensors, latest_checkpoint
    from rlaif.agents.training import make_policy_env

    fields = {f.name for f in dataclasses.fields(TrainPolicyConfig)}
    saved = json.loads((run / "config.json").read_text())
    config = TrainPolicyConfig(**{k: v for k, v in saved.items() if k in fields})
    if config.agent != "sac":
        raise SystemExit(f"{run}: a {config.agent} run; this benchmark reads state-SAC runs")
    ckpt = latest_checkpoint(run / "checkpoint")
    if ckpt is None:
        raise SystemExit(f"{run} has no checkpoint to load (was it run with its checkpoint kept?)")
    envs = env_config(config)
    probe = make_policy_env(envs, seed=0, pixels=False, reward=False)
    agent = agent_for(config, probe.action_spec, torch.device("cpu"))
    probe.close()
    state = _load_tensors(ckpt / "agent.pt")  # tensors and plain data only, with the checkpoint module's errors
    agent.loss.load_state_dict(state["loss"])
    if "policy" in state:
        agent.policy.load_state_dict(state["policy"])
    return config, envs, agent


def replay_late_success(run: Path) -> float:
    """Share of the replay's episodes in the last third of training (of each worker's stream) that succeeded at
    some step."""
    from safetensors.numpy import load_file

    wins = []
    for stream in sorted((run / "checkpoint" / "latest" / "replay").glob("stream_*.safetensors")):
        d = load_file(str(stream))
        first, success = d["first"].reshape(-1).astype(bool), d["success"].reshape(-1)
        starts = np.flatnonzero(first)
        ends = np.r_[starts[1:], len(first)]
        mine = [success[a:b].max() for a, b in zip(starts, ends)]
        wins += mine[2 * len(mine) // 3:]
    if not wins:
        raise SystemExit(f"{run}'s checkpoint holds no replay episodes")
    return float(np.mean(wins))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", required=True, help="run directory pattern with {row} and {seed}")
    p.add_argument("--rows", required=True, help="comma-separated rows (the pattern's {row})")
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out-name", default="eval_mode")
    args = p.parse_args(argv)
    if "{row}" not in args.runs or "{seed}" not in args.runs:
        raise SystemExit("--runs must hold {row} and {seed}, e.g. runs/online_preference/runs/reach/{row}/seed{seed}")
    rows, seeds = args.rows.split(","), [int(s) for s in args.seeds.split(",")]
    missing = [str(Path(args.runs.format(row=r, seed=s))) for r in rows for s in seeds
               if not (Path(args.runs.format(row=r, seed=s)) / "config.json").exists()]
    if missing:
        raise SystemExit(f"no finished run at {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
    torch.set_num_threads(args.threads)
    from rlaif.agents.training import make_policy_env
    from rlaif.eval import evaluate_policy

    runs = []
    for row in rows:
        for seed in seeds:
            run = Path(args.runs.format(row=row, seed=seed))
            config, envs, agent = load_final_agent(run)
            readings = {}
            for sample in (False, True):  # a fresh env with the same seed each time: the same goals
                env = make_policy_env(envs, seed=config.seed + 10_000, pixels=False, reward=False)
                readings[sample] = evaluate_policy(agent.policy, env, args.episodes, sample=sample)[0]["success_rate"]
                env.close()
            recorded = json.loads((run / "metrics.json").read_text())["final_success_rate"]
            runs.append({"task": config.task, "row": row, "seed": seed, "recorded_final": recorded,
                         "deterministic": readings[False], "sampled": readings[True],
                         "replay_last_third": replay_late_success(run)})
            r = runs[-1]
            print(f"{row} seed {seed}: deterministic {r['deterministic']:.2f}  sampled {r['sampled']:.2f}  "
                  f"replay {r['replay_last_third']:.2f}", flush=True)
    summary = []
    for row in rows:
        mine = [r for r in runs if r["row"] == row]
        summary.append({"row": row, "seeds": len(mine), **{k: float(np.mean([r[k] for r in mine])) for k in
                        ("recorded_final", "deterministic", "sampled", "replay_last_third")}})
    print_table(["row", "seeds", "recorded final", "deterministic", "sampled", "replay last third"],
                [[s["row"], s["seeds"], s["recorded_final"], s["deterministic"], s["sampled"], s["replay_last_third"]]
                 for s in summary])
    write_json(args.out_name, {"runs_pattern": args.runs, "episodes": args.episodes, "summary": summary,
                               "runs": runs})


if __name__ == "__main__":
    main()
