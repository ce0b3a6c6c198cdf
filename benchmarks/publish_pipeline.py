"""Copy a finished ``rlaif pipeline --preset cpu`` run's results into ``benchmarks/results/pipeline_cpu/``.

The committed files are the ones the README, the docs and the tests read: the manifest (stage times, versions,
seeds), the dataset card, the critic's backbone recipe, Table 1 in its four readings with the per-task table and
the diagnostics, the reward stage on each task (metrics, reward quality and its Figure 5 plot), the policy
comparison (results, Figures 3 and 4, the feedback rounds) and the report (markdown, HTML, figures, the sample
video). Checkpoints, replays and logs stay in the run directory.

    python benchmarks/publish_pipeline.py runs/pipeline [--to benchmarks/results/pipeline_cpu]

Refuses a run whose stages are not all done and fresh (as ``rlaif pipeline --dry-run`` reads them), or that is
not the cpu preset, before copying anything; the destination's earlier files of these names are removed first
(they stay in git's history); absolute paths inside the checkout are written relative to it. ``bash
scripts/run.sh`` with no arguments runs the cpu pipeline into ``runs/pipeline`` and then this.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TEXT = (".json", ".md", ".csv", ".html")  # absolute paths inside the checkout are written relative to it

# run-relative source -> name in the destination ({task}: each task of the run's reward stage)
FILES = {
    "manifest.json": "manifest.json",
    "dataset/card.md": "dataset_card.md",
    "critic/backbone/backbone.json": "critic_backbone.json",
    "table1/diagnostics.json": "diagnostics.json",
    "table1/diagnostics.md": "diagnostics.md",
    "table1/per_task.json": "per_task.json",
    "reward/{task}/metrics.json": "reward_{task}_metrics.json",
    "reward/{task}/reward_quality.json": "reward_{task}_quality.json",
    "reward/{task}/reward_quality.png": "reward_quality_{task}.png",
    "policy/results.json": "results.json",
    "policy/results.csv": "results.csv",
    "policy/results.md": "results.md",
    "policy/success_curves.png": "success_curves.png",
    "policy/feedback_rounds.png": "feedback_rounds.png",
    "policy/frames_strip_{task}.png": "frames_strip_{task}.png",
}
OPTIONAL = "feedback_rounds"  # a run without online rows has no feedback figure
TABLE1 = ("table1", "table1_binary", "table1_both_orders", "table1_direct", "table1_direct_both_orders")


def stale_stages(run: Path, manifest: dict) -> list[str]:
    """The run's stages that ``rlaif pipeline --dry-run`` would not call fresh (with their state and reason)."""
    from rlaif_recipes.pipeline import PipelineConfig, stage_states

    fields = {**manifest["pipeline"], "out": str(run), "stages": (), "force": (), "dry_run": False}
    config = PipelineConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
    return [f"{name} ({state}: {why})" for name, state, why in stage_states(config) if state != "fresh"]


def sources(run: Path) -> dict[Path, str]:
    """Every file to copy (source -> destination name); a clear exit when the run is not a finished cpu run."""
    manifest_file = run / "manifest.json"
    if not manifest_file.exists():
        raise SystemExit(f"publish_pipeline.py: {run} has no manifest.json; pass an `rlaif pipeline` run directory")
    manifest = json.loads(manifest_file.read_text())
    if manifest.get("preset") != "cpu":
        raise SystemExit(f"publish_pipeline.py: {run} is a {manifest.get('preset')!r} run; "
                         "benchmarks/results/pipeline_cpu holds the cpu preset's")
    stages = manifest.get("stages", {})
    unfinished = [name for name in manifest.get("stage_order", []) if stages.get(name, {}).get("status") != "done"]
    if unfinished:
        raise SystemExit(f"publish_pipeline.py: stages not done in {run}: {', '.join(unfinished)}; rerun "
                         f"`rlaif pipeline --out {run}` to finish them first")
    stale = stale_stages(run, manifest)
    if stale:  # e.g. a report written before its stage's inputs were rerun
        raise SystemExit(f"publish_pipeline.py: stages not fresh in {run}: {'; '.join(stale)}; rerun "
                         f"`rlaif pipeline --out {run}` (`--dry-run` says why)")
    tasks = manifest["pipeline"]["tasks"]
    wanted = {**FILES, **{f"table1/{stem}.{ext}": f"{stem}.{ext}" for stem in TABLE1 for ext in ("json", "md")},
              "report/report.html": None}
    files: dict[Path, str] = {}
    missing = []
    for src, dst in wanted.items():
        for task in tasks if "{task}" in src else [None]:
            path = run / src.format(task=task)
            if path.exists():
                if dst:
                    files[path] = dst.format(task=task)
            elif OPTIONAL not in src:
                missing.append(str(path))
    if missing:
        raise SystemExit(f"publish_pipeline.py: missing in {run}: {', '.join(missing)}; rerun the stage that writes "
                         f"it (`rlaif pipeline --out {run} --force STAGE`)")
    return files


def publish(run: Path, to: Path) -> list[str]:
    """Copy the run's committed files into ``to``; returns their names."""
    files = sources(run)
    to.mkdir(parents=True, exist_ok=True)
    for pattern in [*FILES.values(), *(f"{stem}.{ext}" for stem in TABLE1 for ext in ("json", "md"))]:
        for old in to.glob(pattern.replace("{task}", "*")):  # an earlier run's, e.g. a task this run lacks
            old.unlink()
    for path, name in files.items():
        shutil.copy2(path, to / name)
    shutil.rmtree(to / "report", ignore_errors=True)
    shutil.copytree(run / "report", to / "report")
    for path in to.rglob("*"):
        if path.suffix in TEXT:  # e.g. evaluate-critic's cache keys name the checkpoint by its absolute path
            text = path.read_text()
            if f"{ROOT}/" in text:
                path.write_text(text.replace(f"{ROOT}/", ""))
    return sorted(files.values()) + ["report/"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a finished `rlaif pipeline --preset cpu` run directory")
    parser.add_argument("--to", type=Path, default=HERE / "results" / "pipeline_cpu", help="destination directory")
    args = parser.parse_args()
    names = publish(args.run, args.to)
    print(f"copied {len(names)} files and folders into {args.to}")


if __name__ == "__main__":
    main()
