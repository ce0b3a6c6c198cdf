"""The HTML + markdown report of a pipeline run (``rlaif report``), from the files its stages wrote.

Sections: the run (preset, stage timings, what the models are); Table 1 in the
reading the run's reward labels use, next to the seed paper's numbers, then its
other readings as diagnostics (free generation, the forced binary verdict, ...);
the critic's diagnostics; a sample test pair (the video the critic watched,
its analysis and verdict, the ground truth's chain of thought); reward quality
per task (Figure 5 style); policy success curves (Figure 3 style), the final
success table, the online-feedback rounds and frame strips (Figure 4 style);
the manifest.
"""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path
from typing import Any

from rlaif.eval.comparison import comparison_rows
from rlaif.eval.document import ReportDocument

__all__ = ["PAPER_TABLE1", "PAPER_COLUMNS", "write_report"]

DEFAULT_TITLE = "rlaif: robot learning from AI feedback (CriticGPT reproduction)"

# The seed paper's Table 1 (LLaVA-1.5-7B based CriticGPT, 24K training samples), for comparison.
PAPER_TABLE1 = {
    "LLaVA-1.5": (0.439, 0.412, 0.452, 0.478, 0.444, 0.550),
    "CriticGPT (12.5%)": (0.916, 0.943, 0.545, 0.889, 0.942, 0.631),
    "CriticGPT (25%)": (0.921, 0.970, 0.542, 0.882, 0.855, 0.590),
    "CriticGPT (50%)": (0.925, 0.990, 0.499, 0.981, 1.000, 0.606),
    "CriticGPT (bs=64)": (0.939, 0.972, 0.545, 0.967, 0.892, 0.565),
    "CriticGPT": (0.944, 0.999, 0.706, 1.000, 1.000, 0.746),
}
PAPER_COLUMNS = ("Train.", "Test", "Hard Test", "plate-slide-side", "button-press-topdown-wall", "button-press (hard)")


def _load(path: Path) -> Any:
    return json.loads(path.read_text()) if path.exists() else None


def _section(doc: ReportDocument, title: str, run_dir: Path, rel: str, producer: str) -> Any:
    """Open a section and load ``run_dir/rel``; a missing file is reported (naming its producer) and gives None."""
    doc.heading(title)
    data = _load(run_dir / rel)
    if not data:
        doc.missing(f"RUN/{rel} ({producer})")
    return data


READINGS = {
    "table1": ("free generation", "the paper's way of asking: the verdict parsed from the critic's generated "
                                  "analysis (an unparsable reply counts as wrong and is an abstention)"),
    "table1_binary": ("binary verdict", "'Answer: 1' against 'Answer: 2' forced by their likelihood after the "
                                        "analysis prompt: the paper's 'prompting the model to provide binary judgments'"),
    "table1_both_orders": ("binary verdict read in both orders", "each pair also shown swapped, the margins' difference "
                                                            "cancelling a position bias (not the paper's protocol)"),
    "table1_direct": ("binary judgement prompt", "the verdict right after a prompt that asks for it alone, no "
                                                 "analysis (a critic fine-tuned with --binary-share)"),
    "table1_direct_both_orders": ("binary judgement prompt read in both orders", "that prompt, each pair also shown "
                                                                            "swapped"),
}
"""Table 1's readings: ``table1/<stem>.json`` -> (name, what it is for)."""


def selected_reading(run_dir: Path) -> str:
    """The Table 1 reading whose labels the run's reward uses: its train-reward stage's ``critic_verdict`` (and
    ``critic_swap``), from the manifest; free generation when the run has none."""
    manifest = _load(run_dir / "manifest.json") or {}
    configs = ((manifest.get("stages") or {}).get("train-reward") or {}).get("configs") or [{}]
    verdict, swap = configs[0].get("critic_verdict", "generate"), bool(configs[0].get("critic_swap"))
    stem = {"direct": "table1_direct", "binary": "table1_binary", "scored": "table1_binary"}.get(verdict, "table1")
    if swap and stem != "table1":
        stem = "table1_direct_both_orders" if stem == "table1_direct" else "table1_both_orders"
    return stem


def _table1(doc: ReportDocument, run_dir: Path) -> None:
    free = _section(doc, "Table 1: the critic's judgement accuracy", run_dir, "table1/table1.json",
                    "stage evaluate-critic")
    if not free:
        return
    from rlaif.critic.evaluate import TABLE1_COLUMNS

    tables = {stem: _load(run_dir / "table1" / f"{stem}.json") for stem in READINGS}
    tables["table1"] = free
    headline = selected_reading(run_dir)
    if not tables.get(headline):
        headline = "table1"

    def show(stem: str, caption: str) -> None:
        table = tables[stem]
        splits = [s for s in TABLE1_COLUMNS if any(s in row for row in table.values())]
        titles = [TABLE1_COLUMNS[s] for s in splits]

        def cell(score: dict | None) -> str | None:
            if not score:
                return None
            ci = score.get("ci95")
            return f"{score['accuracy']:.3f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")

        rows = [[row_name] + [cell(row.get(s)) for s in splits] for row_name, row in table.items()]
        pairs = {s: next((row[s]["pairs"] for row in table.values() if s in row), None) for s in splits}
        doc.table(["Model \\ Dataset"] + titles, rows, caption + " (brackets: Wilson 95% intervals); pairs per "
                  "column: " + ", ".join(f"{t} {pairs[s]}" for s, t in zip(splits, titles)))
        abst = {r: max((v.get("abstained", 0) / max(v.get("pairs", 1), 1)) for v in row.values())
                for r, row in table.items()}
        if stem == "table1" and any(abst.values()):
            doc.para("Largest abstention rate per row: " + ", ".join(f"{r} {a:.2f}" for r, a in abst.items()))

    name, purpose = READINGS[headline]
    doc.para(f"Accuracy against the ground-truth rule, ties excluded (as the paper). The headline reading is "
             f"{name}, the one whose labels this run's reward model learns from: {purpose}.")
    show(headline, f"This run, {name}")
    doc.table(["Model \\ Dataset", *PAPER_COLUMNS], [[k, *v] for k, v in PAPER_TABLE1.items()],
              "The seed paper (LLaVA-1.5-7B, 24K training samples, GPUs)")
    others = [stem for stem in READINGS if stem != headline and tables.get(stem)]
    if others:
        doc.heading("Table 1's other readings (diagnostics)", level=3)
        for stem in others:
            name, purpose = READINGS[stem]
            doc.para(f"{name[0].upper()}{name[1:]}: {purpose}.")
            show(stem, f"This run, {name}")


def _diagnostics(doc: ReportDocument, run_dir: Path) -> None:
    diag = _section(doc, "Where the critic's judgement fails: diagnostics", run_dir, "table1/diagnostics.json",
                    "stage evaluate-critic with --diagnostics")
    if not diag:
        return
    from rlaif.critic.diagnostics import diagnostics_lines

    doc.para("Read in order; the first low ceiling is the stage that holds the critic back (accuracies on "
             "non-tie pairs; see rlaif.critic.diagnostics).")
    for line in diagnostics_lines(diag):
        doc.para(line.lstrip("- ").replace("**", ""))


def _sample_pair(doc: ReportDocument, run_dir: Path) -> None:
    doc.heading("A test pair, as the critic saw it")
    replies_file = run_dir / "table1" / "replies" / "criticgpt" / "test.jsonl"
    if not replies_file.exists():
        doc.missing("the critic's replies on the test split (stage evaluate-critic)")
        return
    from rlaif.data.builder import side_by_side
    from rlaif.data.dataset import InstructionDataset
    from rlaif.utils.video import write_video

    reply = json.loads(replies_file.read_text().splitlines()[0])
    item = InstructionDataset(run_dir / "dataset", "test", check_videos=False)[reply["index"]]
    frames = item["frames"].numpy()
    video = write_video(doc.out / "pair.webm", side_by_side(frames[0], frames[1]), fps=2,
                        scale=max(1, 256 // frames.shape[-1]))
    doc.video(video, f"{item['id']} ({item['task']}, unseen in fine-tuning): trajectory 1 left, 2 right")
    verdict = {1: "trajectory 1", 2: "trajectory 2", 0: "equally good", None: "no parsable verdict (abstention)"}
    doc.para(f"Ground truth: {verdict[reply['truth']]}. The critic's generated verdict: "
             f"{verdict.get(reply['verdict'], reply['verdict'])}; its forced binary verdict: "
             f"{verdict[reply.get('binary_verdict')]}.")
    doc.pre("Prompt (question + instruction):\n" + item["question"] + "\n" + item["instruction"])
    doc.pre("The critic's analysis:\n" + reply["reply"].strip())
    doc.pre("Ground-truth chain of thought (from the simulator's god's-eye information):\n" + item["answer"])


def _reward(doc: ReportDocument, run_dir: Path, tasks: list[str]) -> None:
    doc.heading("Reward quality (Figure 5 style)")
    if not tasks:
        doc.missing("RUN/reward/TASK (stage train-reward)")
        return
    doc.para("On held-out episodes of graded quality: each reward's normalised episode return for successful and "
             "failed episodes, the AUC of separating them, and agreement with the ground-truth preference on "
             "held-out segment pairs. The reward model learnt from the critic's labels; the compact LIV was "
             "trained here on the same episodes (the official LIV weights were not used).")
    for task in tasks:
        metrics = _load(run_dir / "reward" / task / "metrics.json")
        if not metrics:
            doc.missing(f"RUN/reward/{task}/metrics.json")
            continue
        rows = [[name, v["auc_success"], v["pairwise_agreement"]] for name, v in metrics["reward_quality"].items()]
        doc.table(["reward", "success AUC", "pairwise agreement"], rows,
                  f"{task}: critic labels agree with the ground truth on "
                  f"{metrics['label_agreement_with_ground_truth']:.3f} of decided training pairs "
                  f"({metrics['abstained']} abstentions of {metrics['train_pairs']})")
        png = run_dir / "reward" / task / "reward_quality.png"
        if png.exists():
            doc.image(png, f"{task}: normalised returns per reward, successful vs failed episodes")


def _policy(doc: ReportDocument, run_dir: Path) -> None:
    results = _section(doc, "Policy learning (Figures 3 and 4 style)", run_dir, "policy/results.json",
                       "stage compare-rewards")
    if not results:
        return
    c = results["config"]
    episodes = c.get("final_eval_episodes") or c["eval_episodes"]
    doc.para(f"Agent {c['agent']}, {c['frames']} frames per run, {len(c['seeds'])} seed(s); the final success over "
             f"{episodes} deterministic evaluation episodes, mean over seeds with a bootstrap 95% interval over "
             f"seeds, the mean of the last 5 evaluations ({c['eval_episodes']} episodes each), and each row paired "
             "seed by seed with the dense (env), sparse and LIV rows where the run has them.")
    header, rows = comparison_rows(results["results"])
    doc.table(header, rows, "Final evaluation")
    if (run_dir / "policy" / "success_curves.png").exists():
        doc.image(run_dir / "policy" / "success_curves.png", "Success rate during training, per reward")
    online = [r for r in results.get("runs", []) if r.get("feedback")]
    if online:
        rows = [[r["task"], r["reward"], r["seed"], f["round"], f["labels_total"],
                 "–" if f.get("teacher_agreement_where_both_decide") is None
                 else f"{f['teacher_agreement_where_both_decide']:.2f}",
                 f"{f['heldout_agreement']:.2f}", f"{f['seconds_per_label']:.2f}"] for r in online for f in r["feedback"]]
        doc.table(["task", "reward", "seed", "round", "labels", "teacher vs truth (both decided)",
                   "reward model vs truth (held-out replay pairs)", "teacher s/label"], rows,
                  "Online feedback: the teacher's labels on the agent's own segments, round by round")
    if (run_dir / "policy" / "feedback_rounds.png").exists():
        doc.image(run_dir / "policy" / "feedback_rounds.png", "Online feedback: label and reward quality per round")
    for strip in sorted((run_dir / "policy").glob("frames_strip_*.png")):
        doc.image(strip, f"Initial, intermediate and final frames of an evaluation episode: {strip.stem[13:]}")


def write_report(run_dir: str | Path, out: str | Path | None = None, *, title: str = DEFAULT_TITLE) -> dict:
    """Write ``out`` (default ``run_dir/report``): ``report.html`` (self-contained) and ``report.md`` with
    ``figures/``, from what ``rlaif pipeline`` wrote into ``run_dir``; a missing piece is reported as missing.
    Returns the two paths."""
    run_dir = Path(run_dir)
    out = Path(out) if out else run_dir / "report"
    shutil.rmtree(out / "figures", ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    manifest = _load(run_dir / "manifest.json") or {}
    doc = ReportDocument(out)
    doc.heading(title, 1)
    stages = manifest.get("stages", {})
    preset = manifest.get("preset", "unknown")
    doc.html.append("<p class='note'>" + html.escape(
        f"Preset '{preset}'. " + ("The critic is the compact CPU model of this repository (a CNN vision encoder and "
                                  "a small Llama LM pretrained here from the dataset, then LoRA + projector "
                                  "fine-tuning), not LLaVA-1.5-7B; every number below comes from the models this "
                                  "run trained, at the scale in the manifest."
                                  if preset != "paper" else "LLaVA-1.5 backbone from the local weights directory "
                                                            "named in the manifest.")) + "</p>")
    doc.md.append(f"> Preset '{preset}'. Every number below comes from the models this run trained; see the "
                  "manifest for the scale.\n")
    if stages:
        doc.table(["stage", "status", "minutes", "finished"],
                  [[name, "this report" if name == "report" and s.get("status") == "running" else s.get("status"),
                    round(s.get("seconds", 0.0) / 60, 1), s.get("finished")]
                   for name, s in stages.items()], "Stages of this run")
    _table1(doc, run_dir)
    _diagnostics(doc, run_dir)
    _sample_pair(doc, run_dir)
    tasks = sorted(p.name for p in (run_dir / "reward").iterdir() if p.is_dir()) if (run_dir / "reward").is_dir() else []
    _reward(doc, run_dir, tasks)
    _policy(doc, run_dir)
    doc.heading("Manifest")
    if manifest:
        doc.html.append("<details><summary>manifest.json (config, versions, seeds, content hashes)</summary>")
        doc.pre(json.dumps(manifest, indent=2))
        doc.html.append("</details>")
    else:
        doc.missing("RUN/manifest.json")
    doc.write(title)
    print(f"report at {out / 'report.html'} (and report.md)")
    return {"html": str(out / "report.html"), "markdown": str(out / "report.md")}
