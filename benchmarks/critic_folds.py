"""Select critic designs on folds of the training tasks, never on the test tasks.

The 16 training tasks are cut into ``--folds`` folds (sorted, task ``i`` in fold ``i % k``: 4 folds of 4 by
default). For each fold a dataset is built from the training store with the other tasks as its training split and
the fold's tasks as its ``test`` split (the cpu preset's pairing, no per-task sets, no videos), so every design is
scored on tasks it did not see, and each of the 16 is held out once. The test tasks' episodes are never read.

Per fold the script records the ceilings of the shown frames (the frame oracle and the instant-state oracle, from
the store's god's-eye facts), the share of pairs each reason decides, and readers of the *true states* at the
shown instants fitted on the fold's training tasks (``rlaif.critic.diagnostics.state_probe_scores``: the
positions alone, with task-agnostic distances, and with each task's own success and progress; linear and MLP):
what a reader could transfer if vision recovered those states exactly. Then, per design and seed, it runs
``bench_vision_transfer.py`` on the fold (the vision encoder pretrained on the fold's training tasks, the linear
Bradley-Terry probe on their pairs; the compact critic reads as well as that probe, docs/experiments/critic.md)
and reads the probe's accuracy on the held-out fold. A design's score for a seed is the mean over folds; over
seeds the table gives the mean, the spread (max - min) and the difference from the baseline ``preset`` seed by
seed: a difference within the seed spread is a tie (at least 3 seeds are needed to call it).

    python benchmarks/critic_folds.py --store runs/pipeline/dataset/trajectories [--variants preset,px96]
        [--seeds 0,1,2] [--folds 4] [--probe-tasks 3 --probe-pairs 700] [--name critic_folds]

``--probe-tasks T``: fit the probe on the pairs of only T of each fold's training tasks (the first T after a
seeded shuffle); with ``--probe-pairs N`` on N of them, so the task count can be varied at a fixed pair count.
Resumable: datasets and finished (fold, seed) runs are kept under ``--work``. Writes
``benchmarks/results/<name>.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import PROBE_DECAY, print_table, probe_decay_arg, write_json  # noqa: E402

from rlaif.collect import TrajectoryStore  # noqa: E402
from rlaif.critic.diagnostics import (  # noqa: E402
    DECIDERS,
    decided_by_scores,
    frame_oracle_scores,
    instant_oracle_scores,
    state_probe_scores,
)
from rlaif.data.builder import DatasetConfig, build_dataset  # noqa: E402
from rlaif.data.dataset import InstructionDataset  # noqa: E402
from rlaif.envs.tasks import TRAIN_TASKS  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))

# the cpu preset's pairing (recipes/dataset.py PRESETS["cpu"]); every fold's held-out tasks get Test's pair count
FOLD_DATASET = dict(segment_length=250, frame_stride=10, num_frames=8, pairs_per_task=300, test_pairs_per_task=300,
                    hard_pairs_per_task=30, analysis_style="grounded", per_task_sets=(), write_videos=False)


def task_folds(tasks, k: int) -> list[tuple[str, ...]]:
    """``k`` disjoint folds of ``tasks`` (sorted; task ``i`` in fold ``i % k``)."""
    tasks = sorted(tasks)
    if not 2 <= k <= len(tasks):
        raise ValueError(f"--folds must be between 2 and {len(tasks)}, got {k}")
    return [tuple(tasks[i::k]) for i in range(k)]


def build_folds(store: str, work: str, k: int, seed: int, dataset: dict | None = None) -> list[dict]:
    """Each fold's dataset (built once, with ``dataset``'s settings: :data:`FOLD_DATASET`'s by default) and its
    ceilings."""
    folds = []
    for f, held in enumerate(task_folds(TRAIN_TASKS, k)):
        out = os.path.join(work, f"fold{f}")
        train = tuple(t for t in sorted(TRAIN_TASKS) if t not in held)
        config = DatasetConfig(train_tasks=train, test_tasks=held, seed=seed, **(dataset or FOLD_DATASET))
        try:
            build_dataset(store, out, config, progress=False)
        except ValueError as exc:  # e.g. the store gained episodes since the fold was built
            raise SystemExit(f"critic_folds.py: fold {f}: {exc}. The folds are built from the store as it is: "
                             "pass another --work, or delete that fold's directory to rebuild it") from None
        ceil_file = os.path.join(out, "ceilings.json")
        if not os.path.exists(ceil_file):
            tstore = TrajectoryStore(store)
            ceilings = {}
            for split in ("train", "test"):
                ds = InstructionDataset(out, split, check_videos=False)
                ceilings[split] = {"frame_oracle": frame_oracle_scores(ds),
                                   "instant_oracle": instant_oracle_scores(ds, tstore),
                                   "decided_by": decided_by_scores(ds)}
            with open(ceil_file, "w") as fh:
                json.dump(ceilings, fh)
        probes_file = os.path.join(out, "state_probes.json")
        if not os.path.exists(probes_file):  # readers of the true states, trained on the fold's training tasks
            tstore = TrajectoryStore(store)
            probes = state_probe_scores(InstructionDataset(out, "train", check_videos=False),
                                        InstructionDataset(out, "test", check_videos=False), tstore)
            with open(probes_file + ".tmp", "w") as fh:
                json.dump(probes, fh)
            os.replace(probes_file + ".tmp", probes_file)
        with open(ceil_file) as fh, open(probes_file) as ph:
            folds.append({"fold": f, "heldout_tasks": list(held), "train_tasks": list(train), "dataset": out,
                          "ceilings": json.load(fh), "state_probes": json.load(ph)})
    return folds


def chosen_probe_tasks(fold: dict, probe_tasks: int, seed: int) -> list[str]:
    """The ``probe_tasks`` of the fold's training tasks the probe is fitted on (a seeded draw; 0: all of them)."""
    if not probe_tasks:
        return list(fold["train_tasks"])
    chosen = list(fold["train_tasks"])
    random.Random(seed).shuffle(chosen)
    return sorted(chosen[:probe_tasks])


def cached_probe(fold: dict, variants: str, seed: int, work: str, probe_tasks: int, probe_pairs: int,
                 appearance_store: str = "", segment_store: str = "",
                 probe_decay: float | str = PROBE_DECAY) -> list[dict] | None:
    """The probe of each variant refitted from the pair features an earlier run of the fold and seed kept
    (``bench_vision_transfer.features_file``): the same probe, without loading a frame or pretraining; ``None``
    unless every variant's features are kept."""
    import argparse

    import bench_vision_transfer as bvt

    names = variants.split(",")
    appearance = appearance_store if any(bvt.VARIANTS[n].get("appearance") for n in names) else ""
    key = bvt.pretraining_key(fold["dataset"], [], fold["train_tasks"], seed, bvt.HOLDOUT, appearance,
                              segment_store)
    stems = {n: bvt.encoder_cache(os.path.join(work, "records"), key, bvt.VARIANTS[n]) for n in names}
    if not all(os.path.exists(s + ".json") and os.path.exists(bvt.features_file(s, bvt.VARIANTS[n]))
               for n, s in stems.items()):
        return None
    _, _, data, _ = bvt.load_validation(fold["dataset"], argparse.ArgumentParser())
    entries = {s: d.entries for s, d in data.items()}
    records = []
    for n, stem in stems.items():
        feats = bvt.load_file(bvt.features_file(stem, bvt.VARIANTS[n]))
        probe = bvt.probe_features(feats, entries, set(chosen_probe_tasks(fold, probe_tasks, seed)), probe_pairs,
                                   seed, probe_decay)
        records.append({"variant": n, "probe": probe, "pretrain_seconds": json.load(open(stem + ".json"))["seconds"],
                        "features_cached": True})
    return records


def run_fold(fold: dict, variants: str, seed: int, work: str, probe_tasks: int, probe_pairs: int,
             threads: int, appearance_store: str = "", segment_store: str = "",
             probe_decay: float | str = PROBE_DECAY) -> list[dict]:
    """``bench_vision_transfer.py`` on one fold and seed (resumable: it keeps its per-variant records), or the
    probe refitted from the features it kept (:func:`cached_probe`)."""
    cached = cached_probe(fold, variants, seed, work, probe_tasks, probe_pairs, appearance_store, segment_store,
                          probe_decay)
    if cached is not None:
        return cached
    name = f"fold{fold['fold']}_s{seed}" + (f"_t{probe_tasks}" if probe_tasks else "") + \
        (f"_p{probe_pairs}" if probe_pairs else "") + (f"_d{probe_decay}" if probe_decay != PROBE_DECAY else "")
    cmd = [sys.executable, os.path.join(HERE, "bench_vision_transfer.py"), "--dataset", fold["dataset"],
           "--variants", variants, "--seed", str(seed), "--name", name, "--work", os.path.join(work, "records"),
           "--threads", str(threads)]
    if probe_tasks:
        cmd += ["--probe-tasks", ",".join(chosen_probe_tasks(fold, probe_tasks, seed))]
    if probe_pairs:
        cmd += ["--probe-pairs", str(probe_pairs)]
    if appearance_store:
        cmd += ["--appearance-store", appearance_store]
    if segment_store:
        cmd += ["--segment-store", segment_store]
    if probe_decay != PROBE_DECAY:
        cmd += ["--probe-decay", str(probe_decay)]
    subprocess.run(cmd, check=True, env={**os.environ, "RLAIF_BENCH_RESULTS": os.path.join(work, "results")})
    records = {}
    for line in open(os.path.join(work, "records", f"{name}.jsonl")):
        try:
            r = json.loads(line)
        except ValueError:
            continue
        records[r["variant"]] = r  # the latest record of each variant
    return [records[v] for v in variants.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True, help="a trajectory store holding the 16 training tasks' episodes "
                        "(e.g. the pipeline's dataset/trajectories)")
    parser.add_argument("--variants", default="preset", help="bench_vision_transfer.py variants, 'preset' first")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--folds", type=int, default=4)
    parser.add_argument("--probe-tasks", type=int, default=0, help="fit the probe on T of each fold's training tasks")
    parser.add_argument("--probe-pairs", type=int, default=0, help="... and on N of their non-tie pairs")
    parser.add_argument("--probe-decay", type=probe_decay_arg, default=PROBE_DECAY,
                        help="the probe's weight decay, or 'inner': chosen per fold, design and seed on held-out "
                             "groups of the fold's own training tasks (the held-out fold never seen)")
    parser.add_argument("--dataset-seed", type=int, default=0, help="seed of the fold datasets' pairing")
    parser.add_argument("--work", default="runs/critic_folds")
    parser.add_argument("--name", default="critic_folds", help="benchmarks/results/<name>.json")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--num-frames", type=int, default=FOLD_DATASET["num_frames"],
                        help="frames shown per segment in the fold datasets (the 'more frames' lever)")
    parser.add_argument("--frame-stride", type=int, default=FOLD_DATASET["frame_stride"],
                        help="env steps between candidate frames (a multiple of the store's frame stride)")
    parser.add_argument("--train-sources", default="",
                        help="only these episode sources in the folds' training splits (e.g. 'graded': the scripted "
                             "experts; default every source); the held-out folds keep every source, and with "
                             "several the table reads each kind of pair (expert, agent, mixed)")
    parser.add_argument("--appearance-store", default="",
                        help="the training episodes recorded with domain randomisation (`rlaif collect --appearance "
                             "S` with --store's tasks, episodes, qualities and seed), for the variant preset-dr")
    parser.add_argument("--segment-store", default="",
                        help="the training episodes recorded with their layout (`rlaif collect --segmentation G`, "
                             "--store's tasks, episodes, qualities and seed), for the variant preset-seg")
    parser.add_argument("--ceilings-only", action="store_true",
                        help="build the folds and report their ceilings (frame and instant oracles), train nothing")
    args = parser.parse_args()
    if not os.path.exists(os.path.join(args.store, "store.json")):
        parser.error(f"--store {args.store}: no trajectory store there (collect one with `rlaif dataset` or "
                     "`rlaif collect`)")
    have = {m.task for m in TrajectoryStore(args.store).metas()}
    missing = sorted(set(TRAIN_TASKS) - have)
    if missing:
        parser.error(f"--store {args.store} lacks the training tasks {missing}")
    if args.variants.split(",")[0] != "preset":
        parser.error("--variants must start with the baseline 'preset'")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
        task_folds(TRAIN_TASKS, args.folds)
    except ValueError as exc:
        parser.error(str(exc))
    dataset = {**FOLD_DATASET, "num_frames": args.num_frames, "frame_stride": args.frame_stride,
               "train_sources": tuple(args.train_sources.split(",")) if args.train_sources else None}
    candidates = FOLD_DATASET["segment_length"] // args.frame_stride + 1
    if not 1 <= args.num_frames <= candidates:
        parser.error(f"--num-frames {args.num_frames}: a segment of {FOLD_DATASET['segment_length']} steps at "
                     f"--frame-stride {args.frame_stride} has {candidates} candidate frames")
    folds = build_folds(args.store, args.work, args.folds, args.dataset_seed, dataset)
    ceilings = {f["fold"]: {"heldout_tasks": f["heldout_tasks"],
                            **{k: f["ceilings"]["test"][k]["accuracy"] for k in ("frame_oracle", "instant_oracle")},
                            "train_instant_oracle": f["ceilings"]["train"]["instant_oracle"]["accuracy"],
                            "decided_by": {r: f["ceilings"]["test"]["decided_by"][r]["share"] for r in DECIDERS},
                            "state_probes": {name: {reader: {"accuracy": rec["test"]["accuracy"],
                                                             "train": rec["train"]["accuracy"],
                                                             "per_task": {t: r["accuracy"] for t, r in
                                                                          rec["test"].get("per_task", {}).items()}}
                                                    for reader, rec in readers.items()}
                                             for name, readers in f["state_probes"].items()}}
                for f in folds}
    for f, c in ceilings.items():
        print(f"fold {f} {c['heldout_tasks']}: frame oracle {c['frame_oracle']:.3f}, instant oracle "
              f"{c['instant_oracle']:.3f} (training tasks {c['train_instant_oracle']:.3f}), decided by "
              + ", ".join(f"{r} {c['decided_by'][r]:.2f}" for r in DECIDERS)
              + "; readers of the true states (linear / mlp): "
              + ", ".join(f"{n} {p['linear']['accuracy']:.3f} / {p['mlp']['accuracy']:.3f}"
                          for n, p in c["state_probes"].items()))
    record = {"store": args.store, "folds": [{k: f[k] for k in ("fold", "heldout_tasks", "train_tasks")}
                                             for f in folds],
              "dataset": dataset, "dataset_seed": args.dataset_seed, "ceilings": ceilings,
              "command": "python benchmarks/critic_folds.py " + " ".join(sys.argv[1:])}
    if args.ceilings_only:
        write_json(args.name, record)
        return
    variants = args.variants.split(",")
    scores: dict[str, dict[int, list[float]]] = {v: {} for v in variants}
    kinds: dict[str, dict[str, dict[int, list[float]]]] = {}  # variant -> pair kind -> seed -> per-fold accuracy
    runs = []
    for seed in seeds:
        for fold in folds:
            for r in run_fold(fold, args.variants, seed, args.work, args.probe_tasks, args.probe_pairs, args.threads,
                              args.appearance_store, args.segment_store, args.probe_decay):
                acc = r["probe"]["test"]["accuracy"]
                scores[r["variant"]].setdefault(seed, []).append(acc)
                runs.append({"variant": r["variant"], "seed": seed, "fold": fold["fold"], "heldout": acc,
                             "train": r["probe"]["train"]["accuracy"], "heldout_pairs": r["probe"]["test"]["pairs"],
                             "heldout_per_kind": r["probe"]["test"].get("per_kind"),
                             "probe_decay": r["probe"].get("decay", 1e-3),
                             "pretrain_seconds": r["pretrain_seconds"]})
                for kind, rec in (r["probe"]["test"].get("per_kind") or {}).items():
                    kinds.setdefault(r["variant"], {}).setdefault(kind, {}).setdefault(seed, []).append(
                        rec["accuracy"])
    summary, rows = {}, []
    base = {s: statistics.mean(a) for s, a in scores["preset"].items()}
    for v in variants:
        per_seed = {s: statistics.mean(a) for s, a in scores[v].items()}
        diffs = [per_seed[s] - base[s] for s in seeds]
        spread = max(per_seed.values()) - min(per_seed.values())
        base_spread = max(base.values()) - min(base.values())
        # a difference within either seed spread is a tie; with fewer than 3 seeds there is no spread to read
        tie = None if len(seeds) < 3 else v == "preset" or abs(statistics.mean(diffs)) <= max(spread, base_spread)
        summary[v] = {"per_seed": per_seed, "mean": statistics.mean(per_seed.values()), "spread": spread,
                      "vs_preset_per_seed": diffs, "vs_preset": statistics.mean(diffs), "tie": tie}
        if v in kinds:  # the held-out folds' accuracy on each kind of pair, mean over folds then seeds
            summary[v]["per_kind"] = {k: statistics.mean(statistics.mean(a) for a in by_seed.values())
                                      for k, by_seed in sorted(kinds[v].items())}
        rows.append([v, summary[v]["mean"], spread, statistics.mean(diffs),
                     "n/a (< 3 seeds)" if tie is None else "tie" if tie else "differs",
                     " / ".join(f"{per_seed[s]:.3f}" for s in seeds)])
    print_table(["variant", "held-out folds (mean of seeds)", "seed spread", "- preset", "", "per seed"], rows)
    for v in variants:
        if "per_kind" in summary[v]:
            print(f"{v}, held-out folds by pair kind: " + ", ".join(f"{k} {a:.3f}"
                                                                    for k, a in summary[v]["per_kind"].items()))
    write_json(args.name, {**record, "seeds": seeds, "probe_tasks": args.probe_tasks or None,
                           "probe_pairs": args.probe_pairs or None, "probe_decay": args.probe_decay,
                           "baseline": "preset", "summary": summary,
                           "runs": runs})


if __name__ == "__main__":
    main()
