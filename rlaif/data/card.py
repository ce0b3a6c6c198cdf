"""The dataset card: counts per task and split, label balance, hard subset, template use, a preview."""

from __future__ import annotations

import json
import re
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Sequence

from rlaif.data.outcome import preference_to_verdict

__all__ = ["make_card", "write_card"]

_VERDICT_NAMES = {1: "traj 1 better", 2: "traj 2 better", 0: "comparable"}


def make_card(samples: Sequence, manifest: dict[str, Any], stats: dict[str, Any]) -> dict[str, Any]:
    """Statistics computed from the planned samples (nothing is typed in by hand)."""
    per_split_task: dict[str, Counter] = defaultdict(Counter)
    labels: dict[str, Counter] = defaultdict(Counter)
    reasons: dict[str, Counter] = defaultdict(Counter)
    hard: Counter = Counter()
    order: Counter = Counter()
    templates: dict[str, Counter] = defaultdict(Counter)
    for s in samples:
        verdict = preference_to_verdict(s.preference)
        per_split_task[s.split][s.task] += 1
        labels[s.split][_VERDICT_NAMES[verdict]] += 1
        reasons[s.split][s.reason] += 1
        hard[s.split] += int(s.hard)
        order["video_first" if s.video_first else "text_first"] += 1
        for kind, idx in s.template_ids.items():
            templates[re.sub(r"_[12]$", "", kind)][idx] += 1  # success_1 and success_2 pool
    return {
        "schema": manifest["schema"],
        "total_samples": len(samples),
        "num_segments": manifest["num_segments"],
        "segment_frames_shape": manifest["segment_frames_shape"],
        "samples_per_split": {k: sum(v.values()) for k, v in sorted(per_split_task.items())},
        "samples_per_split_and_task": {k: dict(sorted(v.items())) for k, v in sorted(per_split_task.items())},
        "labels_per_split": {k: dict(v) for k, v in sorted(labels.items())},
        "reasons_per_split": {k: dict(v) for k, v in sorted(reasons.items())},
        "hard_pairs_per_split": dict(sorted(hard.items())),
        "turn_order": dict(order),
        "template_use": {k: {str(i): n for i, n in sorted(v.items())} for k, v in sorted(templates.items())},
        "episodes_per_split": {k: len(v) for k, v in stats["split_episodes"].items()},
        "shortfall": stats["shortfall"],
        "config": manifest["config"],
    }


def _md_table(headers: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def write_card(out: Path, card: dict[str, Any], samples: Sequence, bank) -> None:
    """Write ``card.json``, ``card.md``, ``card_labels.png`` and ``preview/`` (a sample per split)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rlaif.utils.video import contact_sheet, write_png

    (out / "card.json").write_text(json.dumps(card, indent=2))
    splits = list(card["samples_per_split"])
    label_names = list(_VERDICT_NAMES.values())
    md = [
        "# Dataset card",
        "",
        f"{card['total_samples']} samples, {card['num_segments']} distinct segments, frames per segment "
        f"{card['segment_frames_shape']} (uint8, K x C x H x W). Generated from the data by `rlaif dataset`.",
        "",
        "## Samples and labels per split",
        "",
        _md_table(["split", "samples", "episodes", *label_names, "hard pairs"],
                  [[s, card["samples_per_split"][s], card["episodes_per_split"].get(s, 0),
                    *[card["labels_per_split"][s].get(n, 0) for n in label_names],
                    card["hard_pairs_per_split"].get(s, 0)] for s in splits]),
        "",
        "## Deciding reason per split",
        "",
        _md_table(["split", "success", "speed", "progress", "tie_speed", "tie_progress"],
                  [[s, *[card["reasons_per_split"][s].get(r, 0) for r in
                         ("success", "speed", "progress", "tie_speed", "tie_progress")]] for s in splits]),
        "",
        "## Samples per task",
        "",
        _md_table(["split", "task", "samples"],
                  [[s, t, n] for s in splits for t, n in card["samples_per_split_and_task"][s].items()]),
        "",
        "## Template use",
        "",
        _md_table(["sentence type", "uses per template"],
                  [[k, ", ".join(f"#{i}: {n}" for i, n in v.items())] for k, v in card["template_use"].items()]),
        "",
        f"Turn order: {card['turn_order']}. No episode appears in two splits.",
    ]
    if card["shortfall"]:
        md += ["", f"Hard sets short of their target (pairs missing): {card['shortfall']}"]
    (out / "card.md").write_text("\n".join(md) + "\n")

    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(splits)), 3))
    bottom = [0] * len(splits)
    for name in label_names:
        vals = [card["labels_per_split"][s].get(name, 0) for s in splits]
        ax.bar(splits, vals, bottom=bottom, label=name)
        bottom = [b + v for b, v in zip(bottom, vals)]
    ax.set_ylabel("samples")
    ax.set_title("label balance per split")
    ax.legend(fontsize=7)
    plt.xticks(rotation=20, fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "card_labels.png", dpi=120)
    plt.close(fig)

    preview = out / "preview"
    preview.mkdir(exist_ok=True)
    text = ["# Preview: one sample per split", ""]
    first = {}
    for s in samples:
        first.setdefault(s.split, s)
    for split, s in first.items():
        a, b = bank[s.segments[0]], bank[s.segments[1]]
        rows = [(f"trajectory 1 ({s.episodes[0]}, from step {s.starts[0]})", a),
                (f"trajectory 2 ({s.episodes[1]}, from step {s.starts[1]})", b)]
        write_png(preview / f"{s.id}.png", contact_sheet(rows, columns=a.shape[0]))
        text += [f"## {s.id}", "", f"![{s.id}]({s.id}.png)", "", f"**human:** {s.conversations[0]['value']}", "",
                 f"**gpt:** {s.conversations[1]['value']}", ""]
    (preview / "README.md").write_text("\n".join(text))
