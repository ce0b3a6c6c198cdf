"""Results at a glance: the README's headline tables, generated from the committed JSON under benchmarks/results/.

    python benchmarks/summary.py            # rewrite the block between the README's summary markers
    python benchmarks/summary.py --check    # exit 1 with a diff when the README's block is not what this writes

Nothing in the block is typed by hand: each table is read from the file it names. The paper's figures are the
only constants (``PAPER_TABLE1``). Standard library only, so it runs without the project installed.
"""

from __future__ import annotations

import argparse
import difflib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"
START, END = "<!-- summary:start -->", "<!-- summary:end -->"

COLUMNS = (("train", "Train."), ("test", "Test"), ("hard_test", "Hard Test"), ("plate-slide-side", "plate-slide-side"),
           ("button-press-topdown-wall", "button-press-topdown-wall"), ("button-press-hard", "button-press (hard)"))
"""Table 1's columns: the split names of ``table1*.json`` and the paper's headings."""

# The seed paper's Table 1 ("Comparison of judgement accuracy on the collected dataset", Liu et al., "Enhancing
# Robotic Manipulation with AI Feedback from Multimodal Large Language Models"): LLaVA-1.5-7B fine-tuned on 24K
# training samples of 16 tasks, tested on 7.5K samples of 5 other tasks; the first and the last row of its table.
PAPER_TABLE1 = {
    "paper: CriticGPT (LLaVA-1.5-7B, fine-tuned)": (0.944, 0.999, 0.706, 1.000, 1.000, 0.746),
    "paper: LLaVA-1.5 zero-shot": (0.439, 0.412, 0.452, 0.478, 0.444, 0.550),
}

READINGS = (("table1_direct_both_orders.json", "compact, binary judgement prompt, both orders"),
            ("table1_binary.json", "compact, binary verdict after its own analysis"),
            ("table1.json", "compact, free generation (verdict parsed from its critique)"))
"""The compact critic's Table 1 files in ``pipeline_cpu/`` and what each reads."""

REWARD_ORDER = ("env", "sparse", "liv", "critic-offline", "critic-online", "oracle-online")


def _load(path: Path):
    return json.loads(path.read_text())


def _rel(path: Path) -> str:
    try:
        return path.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return path.as_posix()


def _table(header: list[str], rows: list[list[str]], left: tuple[int, ...] = (0,)) -> list[str]:
    """A markdown table; the columns in ``left`` (indices, negative from the end) left-aligned, numbers right."""
    left_set = {i % len(header) for i in left}
    align = ["---" if i in left_set else "---:" for i in range(len(header))]
    return ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"] + ["| " + " | ".join(r) + " |" for r in rows]


def table1_rows(results_dir: Path) -> list[str]:
    """Table 1 of the committed CPU pipeline run beside the paper's."""
    run = results_dir / "pipeline_cpu"
    rows = []
    for name, label in READINGS:
        splits = _load(run / name)["CriticGPT"]
        cells = []
        for key, _ in COLUMNS:
            s = splits[key]
            lo, hi = s["ci95"]
            cells.append(f"{s['accuracy']:.3f} [{lo:.2f}, {hi:.2f}]")
        rows.append([label, *cells, f"`{name}`"])
    pairs = _load(run / READINGS[0][0])["CriticGPT"]
    rows += [[label, *(f"{v:.3f}" for v in values), "the paper's Table 1"] for label, values in PAPER_TABLE1.items()]
    return [f"**Table 1**: accuracy on the non-tie pairs of each column (Wilson 95% intervals; "
            f"{' / '.join(str(pairs[k]['pairs']) for k, _ in COLUMNS)} pairs), the `cpu` preset's compact critic "
            f"from `{_rel(run)}/` beside the paper's figures.", "",
            *_table(["critic, reading", *(h for _, h in COLUMNS), "file"], rows, left=(0, -1))]


CRITIC_SEEDS = "critic_seeds.json"
"""The cpu preset's critic at several seeds, the whole chain per seed (``benchmarks/critic_seeds.py``)."""


def critic_seed_rows(results_dir: Path) -> list[str]:
    """The cpu preset's critic at each seed of :data:`CRITIC_SEEDS` and their mean: Table 1's binary judgement in
    both orders, free generation on Test and the agent's own segments."""
    path = results_dir / CRITIC_SEEDS
    data = _load(path)
    keys = ("train", "test", "hard_test", "free_test", "agent_segments")
    rows = [[str(r["seed"]), f"{r['train']:.3f}", f"{r['test']:.3f} ({r['test_pairs']})", f"{r['hard_test']:.3f}",
             f"{r['free_test']:.3f}", f"{r['agent_segments']:.3f} ({r['agent_segments_pairs']})"]
            for r in data["seeds"]]
    rows.append(["mean", *(f"{data['mean'][k]:.3f}" for k in keys)])
    tasks = ", ".join(dict.fromkeys(data["settings"]["agent_tasks"]))
    return [f"**The critic at {len(data['seeds'])} seeds** (`{data['preset']}` preset, the whole chain per seed: "
            f"dataset, vision backbone, fine-tuning) from `{_rel(path)}`{'' if data['complete'] else ' (incomplete)'}"
            ": the binary judgement in both orders, free generation on Test, and the critic on the truth-decided "
            f"pairs of the agent's own segments (SAC runs on {tasks}, training tasks):", "",
            *_table(["seed", "Train.", "Test (pairs)", "Hard Test", "free generation, Test",
                     "agent's segments (pairs)"], rows)]


def reward_rows(results_dir: Path) -> list[str]:
    """The critic-labelled reward model of the pipeline run on reach (a task the critic never saw)."""
    path = results_dir / "pipeline_cpu" / "reward_reach_metrics.json"
    m = _load(path)
    quality = m["reward_quality"]
    rows = [["success vs failure AUC", *(f"{q['auc_success']:.2f}" for q in quality.values())],
            ["pairwise agreement with the truth", *(f"{q['pairwise_agreement']:.2f}" for q in quality.values())]]
    return [f"**The reward model** on `{m['task']}` from `{_rel(path)}`: the critic's labels agree with the ground "
            f"truth on {m['label_agreement_where_both_decide']:.2f} of the {m['decided_pairs']} training pairs the "
            f"truth decides ({m['train_pairs']} labelled); each reward on {m['val_episodes']} held-out episodes:", "",
            *_table(["on held-out episodes", *quality], rows)]


POLICY_RESULTS = "online_preference"
"""The policy comparison of every reward row under the adopted design (E64: 60K frames, 5 seeds),
``benchmarks/results/<this>/results.json``."""


def policy_rows(results_dir: Path) -> list[str]:
    """Final success per task and reward, from :data:`POLICY_RESULTS`' ``results.json``: its ``runs`` rows (``task``,
    ``reward``, ``seed``, ``frames``, ``final_success``, ``curve``; a dict holding ``runs`` or the list itself), each
    row with its bootstrap 95% interval over seeds and, paired by seed, against the dense reward (a ratio), sparse
    and LIV (differences): the comparison's own table (:func:`rlaif.eval.comparison.comparison_table`)."""
    from rlaif.eval.comparison import comparison_rows, comparison_table

    path = results_dir / POLICY_RESULTS / "results.json"
    data = _load(path)
    runs = data["runs"] if isinstance(data, dict) else data
    order = lambda w: REWARD_ORDER.index(w) if w in REWARD_ORDER else len(REWARD_ORDER)  # noqa: E731
    tasks = list(dict.fromkeys(r["task"] for r in runs))
    runs = sorted(runs, key=lambda r: (tasks.index(r["task"]), order(r["reward"])))
    table = comparison_table([{**r, "label": r["reward"], "final_env_return": r.get("final_env_return", 0.0)}
                              for r in runs])
    header, rows = comparison_rows(table)
    keep = [header.index(h) for h in ("task", "reward", "seeds", "final success [95% CI]", "last 5 evaluations",
                                      "x dense [95% CI]", "- sparse [95% CI]", "- LIV [95% CI]")]
    frames = sorted({int(r["frames"]) for r in runs})
    episodes = sorted({int(r["eval_episodes"]) for r in runs if "eval_episodes" in r})
    return [f"**Policies** (SAC on state, {'/'.join(f'{f // 1000}K' for f in frames)} frames) from `{_rel(path)}`: "
            f"final success rate{f' over {episodes[0]} evaluation episodes' if len(episodes) == 1 else ''}, mean "
            "over seeds with its bootstrap 95% interval, the mean of the last 5 evaluations, and each row against "
            "the dense reward (a ratio), sparse and LIV (differences), paired by seed:", "",
            *_table([header[i] for i in keep], [[row[i] for i in keep] for row in rows], left=(0, 1))]


def stage_rows(results_dir: Path) -> list[str]:
    """The pipeline run's stage times, from its manifest."""
    path = results_dir / "pipeline_cpu" / "manifest.json"
    m = _load(path)
    stages = [s for s in m["stage_order"] if s in m["stages"]]
    total = sum(m["stages"][s]["seconds"] for s in stages)
    cpus, cuda = m["machine"]["cpus"], m["machine"]["cuda"]
    return [f"**Stage times** in minutes of that `{m['preset']}` run, started {m['created'][:10]} on {cpus} CPU cores "
            f"({'with' if cuda else 'no'} CUDA), from `{_rel(path)}`:", "",
            *_table([*stages, "all stages"], [[*(f"{m['stages'][s]['seconds'] / 60:.1f}" for s in stages),
                                              f"{total / 60:.1f}"]], left=())]


def render(results_dir: Path = RESULTS) -> str:
    """The block between the markers (markers excluded), ending with a newline."""
    parts = [f"<!-- generated by `python benchmarks/summary.py` from {_rel(results_dir)}/; do not edit by hand -->"]
    for section in (table1_rows, critic_seed_rows, reward_rows, policy_rows, stage_rows):
        parts += ["", *section(results_dir)]
    return "\n".join(parts) + "\n"


def split_readme(text: str) -> tuple[str, str, str]:
    """(before and the start marker, the block, the end marker and after); ValueError without both markers."""
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise ValueError(f"README needs one {START} line followed by one {END} line")
    head, rest = text.split(START, 1)
    block, tail = rest.split(END, 1)
    return head + START + "\n", block.lstrip("\n"), END + tail


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write: exit 1 with a diff when stale")
    parser.add_argument("--readme", type=Path, default=README, help="the file holding the markers")
    parser.add_argument("--results", type=Path, default=RESULTS, help="the results directory")
    args = parser.parse_args(argv)
    text = args.readme.read_text()
    try:
        head, block, tail = split_readme(text)
    except ValueError as exc:
        print(f"{args.readme}: {exc}", file=sys.stderr)
        return 2
    new = render(args.results)
    if args.check:
        if block == new:
            return 0
        sys.stdout.writelines(difflib.unified_diff(block.splitlines(True), new.splitlines(True),
                                                   f"{args.readme} (summary block)", "python benchmarks/summary.py"))
        print(f"\n{args.readme}: the summary block is stale; run `python benchmarks/summary.py`", file=sys.stderr)
        return 1
    if block != new:
        args.readme.write_text(head + new + tail)
        print(f"{args.readme}: summary block rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main())
