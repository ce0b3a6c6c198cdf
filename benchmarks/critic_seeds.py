"""The critic of a pipeline preset at several seeds, the whole chain (dataset, vision backbone, fine-tuning), scored
on the test tasks and on the agent's own segments.

For each seed the script runs ``rlaif pipeline --preset P --seed S --stages dataset,finetune,evaluate-critic`` into
``WORK/seedS`` (resumable: a finished stage is kept), then reads from its Table 1:

- ``train``, ``test``, ``hard_test``: the binary judgement read in both orders (ties excluded), as the headline;
- ``test_pairs``: the decided test pairs;
- ``free_test``: free generation (the analysis, then the verdict) on Test;
- ``train_per_kind`` when the train split mixes trajectory sources (``rlaif dataset --snapshots DIR``): Train's binary
  judgement per pair kind (``graded``: both scripted experts, ``graded+snapshots``, ``snapshots``), so a design
  that adds agent trajectories is compared with the graded-only one on the same kind of pairs;

and asks the seed's critic about pairs of the agent's own segments drawn from the replays of online runs on
training tasks (``--agent-runs``; ``rlaif train-policy --sim-state`` runs or runs whose replay keeps the frames),
with ``benchmarks/bench_segment_labels.py``: ``agent_segments`` is the share of the pairs the truth decides that
the critic gets right (a tie counts as wrong), ``agent_segments_pairs`` their number, over all runs.

    python benchmarks/critic_seeds.py --seeds 0,1,2 --agent-runs RUN_A,RUN_B [--preset cpu] [--work runs/critic_seeds]

Writes ``benchmarks/results/<--name>.json``: ``{"preset", "settings", "seeds": [{"seed", "train", "test",
"hard_test", "test_pairs", "free_test", "agent_segments", "agent_segments_pairs", "machine", ...}], "mean": {...},
"complete", "command"}`` after every seed (``complete``: every seed asked for is in it), and prints the table.
``--keep-results`` keeps the rows of seeds already in that file when its settings are these (a run directory is
not needed for them: the seeds can be run on different days), and runs the others. The test tasks are only
scored here; nothing is selected on them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import RESULTS, print_table, write_json  # noqa: E402

import torch  # noqa: E402

from rlaif.critic.diagnostics import pair_kind, verdict_record  # noqa: E402
from rlaif.critic.evaluate import both_orders_verdict  # noqa: E402
from rlaif.envs.tasks import TRAIN_TASKS  # noqa: E402

HERE = Path(__file__).resolve().parent
SPLITS = ("train", "test", "hard_test")
KEYS = ("train", "test", "hard_test", "free_test", "agent_segments")
"""The figures of each seed's row that the result averages."""


def check_agent_runs(runs: list[Path]) -> list[str]:
    """The runs' tasks; a clear exit unless they are finished SAC runs on at least two distinct training tasks."""
    tasks = []
    for run in runs:
        config = run / "config.json"
        if not config.exists():
            raise SystemExit(f"--agent-runs: {run} has no config.json; pass `rlaif train-policy` output directories")
        task = json.loads(config.read_text()).get("task")
        if task not in TRAIN_TASKS:
            raise SystemExit(f"--agent-runs: {run} is a run on {task!r}, not a training task; the agent's segments "
                             f"are read on training tasks only ({', '.join(TRAIN_TASKS)})")
        tasks.append(task)
    if len(set(tasks)) < 2:
        raise SystemExit(f"--agent-runs: need runs on at least two training tasks, got {sorted(set(tasks))}")
    return tasks


def table1_reading(table1: Path) -> dict:
    """The seed's Table 1 figures: the binary judgement in both orders per split, free generation on Test."""
    both = json.loads((table1 / "table1_direct_both_orders.json").read_text())["CriticGPT"]
    free = json.loads((table1 / "table1.json").read_text())["CriticGPT"]
    out = {split: both[split]["accuracy"] for split in SPLITS}
    out["test_pairs"] = both["test"]["pairs"]
    out["free_test"] = free["test"]["accuracy"]
    out["free_test_said_tie"] = free["test"]["said_tie"] / free["test"]["pairs"]
    return out


def train_per_kind(run: Path) -> dict | None:
    """Train's binary judgement (both orders, ties excluded) per pair kind (:func:`verdict_record`'s
    ``per_kind``), from the run's Table 1 replies; ``None`` when the train split holds one kind only."""
    entries = {e["id"]: e for e in json.loads((run / "dataset" / "train.json").read_text())}
    if len({pair_kind(e) for e in entries.values()}) < 2:
        return None
    with open(run / "table1" / "replies" / "criticgpt" / "train.jsonl") as f:
        records = [r for r in map(json.loads, f) if r["truth"] in (1, 2)]
    said = torch.tensor([both_orders_verdict(r, "direct_logp") for r in records])
    scored = [entries[r["id"]] for r in records]
    return verdict_record(said, scored, range(len(scored))).get("per_kind")


def agent_segments(critic: Path, runs: list[Path], work: Path, *, length: int, frames: int, pairs: int,
                   threads: int) -> dict:
    """The critic's accuracy on the truth-decided pairs of the runs' own segments, summed over the runs."""
    right = decided = 0
    per_run = {}
    for run in runs:
        # keyed by the run's own path, so reordering --agent-runs cannot pair a cached result with another run
        name = f"segments_{critic.parent.name}_{hashlib.sha256(str(run.resolve()).encode()).hexdigest()[:12]}"
        out = work / "results" / f"{name}.json"
        if not out.exists():
            subprocess.run([sys.executable, str(HERE / "bench_segment_labels.py"), "--run", str(run),
                            "--critic-run", str(critic), "--lengths", str(length), "--baseline", str(length),
                            "--frames", str(frames), "--pairs", str(pairs), "--threads", str(threads),
                            "--name", name], check=True,
                           env={**os.environ, "RLAIF_BENCH_RESULTS": str(work / "results")})
        result = json.loads(out.read_text())
        row = result["results"][0]
        per_run[str(run)] = {"task": result["config"]["task"], "agreement": row["agreement"],
                             "decided": row["truth_decided"]}
        right += round(row["agreement"] * row["truth_decided"]) if row["truth_decided"] else 0
        decided += row["truth_decided"]
    return {"agent_segments": right / decided if decided else float("nan"), "agent_segments_pairs": decided,
            "agent_segments_per_run": per_run}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--agent-runs", required=True, help="comma-separated `rlaif train-policy` runs on >= 2 "
                        "training tasks (--sim-state, or a replay with the frames)")
    parser.add_argument("--segment", type=int, default=125,
                        help="agent segment length in env steps (the online default)")
    parser.add_argument("--frames", type=int, default=25, help="frames per agent segment")
    parser.add_argument("--pairs", type=int, default=256, help="agent segment pairs per run")
    parser.add_argument("--overrides", default="", help="passed to `rlaif pipeline --overrides`")
    parser.add_argument("--work", default="runs/critic_seeds", type=Path)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--name", default="critic_seeds", help="benchmarks/results/<name>.json")
    parser.add_argument("--keep-results", action="store_true",
                        help="keep the rows of seeds already in benchmarks/results/<name>.json with these settings")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    runs = [Path(r) for r in args.agent_runs.split(",") if r]
    settings = {"preset": args.preset, "overrides": args.overrides, "segment": args.segment, "frames": args.frames,
                "pairs": args.pairs, "agent_tasks": check_agent_runs(runs)}
    kept = kept_rows(RESULTS / f"{args.name}.json", settings) if args.keep_results else {}
    command = "python benchmarks/critic_seeds.py " + shlex.join(argv or sys.argv[1:])
    rows = []
    for seed in seeds:
        out = args.work / f"seed{seed}"
        if seed in kept:
            row = kept[seed]
            if "train_per_kind" not in row and (out / "table1").exists():  # a row written before it was read
                row.update(train_per_kind=train_per_kind(out))
            rows.append(row)
            continue
        cmd = [sys.executable, "-m", "rlaif_recipes.cli", "pipeline", "--out", str(out), "--preset", args.preset,
               "--seed", str(seed), "--stages", "dataset,finetune,evaluate-critic", "--no-progress"]
        if args.overrides:
            cmd += ["--overrides", args.overrides]
        subprocess.run(cmd, check=True)
        row = {"seed": seed, **table1_reading(out / "table1"), "train_per_kind": train_per_kind(out)}
        row.update(agent_segments(out / "critic", runs, args.work, length=args.segment, frames=args.frames,
                                  pairs=args.pairs, threads=args.threads))
        manifest = json.loads((out / "manifest.json").read_text())["stages"]
        row["stage_seconds"] = {s: manifest[s]["seconds"] for s in ("dataset", "finetune", "evaluate-critic")}
        row["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count()}
        rows.append(row)
        write_rows(args.name, settings, rows, seeds, command)
    write_rows(args.name, settings, rows, seeds, command, show=True)
    return 0


def kept_rows(path: Path, settings: dict) -> dict[int, dict]:
    """The rows of an earlier result with the same settings, by seed; a clear exit when its settings differ."""
    if not path.exists():
        return {}
    earlier = json.loads(path.read_text())
    if earlier.get("settings") != settings:
        raise SystemExit(f"--keep-results: {path} was made with other settings ({earlier.get('settings')}, "
                         f"now {settings}); pass another --name, or drop --keep-results to rerun every seed")
    return {row["seed"]: row for row in earlier["seeds"]}


def write_rows(name: str, settings: dict, rows: list[dict], seeds: list[int], command: str,
               show: bool = False) -> None:
    """The result so far: the rows, their mean, and whether every seed asked for is in it."""
    mean = {k: statistics.fmean(r[k] for r in rows) for k in KEYS}
    if show:
        print_table(["seed", *KEYS, "test pairs", "agent pairs"],
                    [[r["seed"], *(r[k] for k in KEYS), r["test_pairs"], r["agent_segments_pairs"]] for r in rows]
                    + [["mean", *(mean[k] for k in KEYS), "", ""]])
    write_json(name, {"preset": settings["preset"], "settings": settings, "seeds": rows, "mean": mean,
                      "complete": sorted(r["seed"] for r in rows) == sorted(seeds), "command": command})


if __name__ == "__main__":
    raise SystemExit(main())
