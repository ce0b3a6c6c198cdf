"""``rlaif evaluate-critic``: the seed paper's Table 1 for fine-tuned critics (and zero-shot LLaVA-1.5).

For the first fine-tuning run given (``--runs``; the paper's batch 32) at each
of its checkpoints at 12.5 / 25 / 50 / 100 % of training, and for the final
checkpoint of every further run (e.g. batch 64), generate the critic's reply to every
non-tie pair of each split, parse the verdict, and score accuracy against the
ground truth (abstentions count as wrong and are reported). Further runs give
the "CriticGPT (bs=N)" rows. ``--llava-dir`` adds the zero-shot LLaVA-1.5 row (no adapter).
Writes ``OUT/table1.{md,csv,json}`` (verdicts parsed from the generated
replies), ``OUT/table1_binary.{md,csv,json}`` (the forced binary verdict,
see :mod:`rlaif.critic.evaluate`) and ``OUT/table1_both_orders.{md,csv,json}`` (that verdict read with the
pair shown both ways, ``--both-orders``, on by default; not the paper's protocol),
``OUT/table1_direct[_both_orders].{md,csv,json}`` (the verdict right after the binary judgement prompt, no
analysis; ``--direct``, on by default), every reply in ``OUT/replies/ROW/SPLIT.jsonl``
(a rerun with the same checkpoint and protocol reuses them: nothing is generated twice) and prints the table.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import rlaif  # noqa: F401
import torch

from rlaif_recipes._config import cfg, require_dir, start_run
from rlaif.critic.checkpoint import CriticSpec, build_critic, load_trainable
from rlaif.critic.training import FRACTIONS
from rlaif.critic.evaluate import (TABLE1_COLUMNS, judge_direct, judge_split, judge_swapped, missing_direct,
                                   per_task_scores, score, write_table1)
from rlaif.data.dataset import InstructionDataset
from rlaif.utils import atomic_write_text


@dataclass
class EvaluateCriticConfig:
    """Reproduce Table 1: judgement accuracy of critic checkpoints on every dataset split."""

    PRESET_STAGE: ClassVar[str] = "evaluate-critic"
    """``--preset P`` at the command line: the defaults are ``rlaif pipeline --preset P``'s evaluate-critic settings."""

    out: str = cfg("runs/critic_eval", "output directory")
    runs: tuple[str, ...] = cfg(("runs/critic",), "fine-tuning run directories (rlaif finetune --out)")
    dataset: str = cfg("runs/dataset", "the instruction dataset")
    splits: tuple[str, ...] = cfg((), "splits (columns), in order; default: every Table 1 split the dataset has")
    fractions: tuple[float, ...] = cfg(FRACTIONS, "checkpoints of the first run to score (fractions of training)")
    max_pairs: Optional[int] = cfg(None, "non-tie pairs per split at most, drawn evenly across tasks (None = all)")
    train_max_pairs: Optional[int] = cfg(400, "non-tie pairs of the training split at most (None = all; it is "
                                              "the largest split by far)")
    diagnostics: bool = cfg(True, "write diagnostics.json for the final checkpoint (frame oracle, vision, "
                                  "feature probe, binding, verdict source; needs the train split)")
    diagnostic_pairs: int = cfg(128, "non-tie pairs per split for the binding and verdict-source diagnostics")
    llava_dir: Optional[str] = cfg(None, "local llava-hf LLaVA-1.5 directory: adds the zero-shot row")
    both_orders: bool = cfg(True, "also judge every pair with the two videos exchanged and write "
                                  "table1_both_orders.{md,csv,json}: the binary verdict read in both orders, "
                                  "which cancels a position bias (not the paper's protocol; doubles the cost)")
    direct: bool = cfg(True, "also read the verdict right after the binary judgement prompt (no analysis; one "
                             "forward pass per pair and order) and write table1_direct.{md,csv,json} (and "
                             "table1_direct_both_orders with --both-orders); near chance unless the critic was "
                             "trained on that format (rlaif finetune --binary-share)")
    batch_size: int = cfg(16, "pairs per generation batch")
    max_new_tokens: int = cfg(160, "tokens generated per reply")
    device: str = cfg("cpu", "cpu or cuda")
    threads: int = cfg(0, "torch threads; 0 = default")
    progress: bool = cfg(True, "show progress bars")


CONFIG = EvaluateCriticConfig


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def rows_of(config: EvaluateCriticConfig) -> list[tuple[str, CriticSpec, Optional[Path]]]:
    """(row name, how to build its critic, checkpoint or None for zero-shot) in the paper's order."""
    rows = []
    for i, run in enumerate(config.runs):
        run = Path(run)
        spec_path = run / "critic.json"
        if not spec_path.exists():
            raise FileNotFoundError(f"{run} is not a fine-tuning run (no critic.json); run `rlaif finetune --out {run}`")
        spec = CriticSpec(**json.loads(spec_path.read_text()))
        batch_size = json.loads((run / "config.json").read_text())["batch_size"]
        fracs = config.fractions if i == 0 else (1.0,)  # the first run is the reference (paper: batch 32)
        for f in sorted(fracs):
            ckpt = run / "checkpoints" / f"frac_{f:g}"
            if not (ckpt / "trainable.safetensors").exists():
                raise FileNotFoundError(f"{ckpt} is missing: is the run at {run} finished? (rerun rlaif finetune to resume)")
            if i == 0:
                name = "CriticGPT" if f == 1.0 else f"CriticGPT ({100 * f:g}%)"
            else:
                name = f"CriticGPT (bs={batch_size})"
            rows.append((name, spec, ckpt))
    rows.sort(key=lambda r: (r[0] == "CriticGPT", r[0]))  # the final row last, as in the paper
    names = [r[0] for r in rows]
    rows = [(f"{n} [{Path(str(c)).parent.parent.name}]" if names.count(n) > 1 else n, sp, c) for n, sp, c in rows]
    if config.llava_dir:
        rows.insert(0, ("LLaVA-1.5", CriticSpec(backbone="llava", path=config.llava_dir), None))
    return rows


def write_diagnostics(config: EvaluateCriticConfig, out: Path, rows, datasets: dict, records: dict) -> None:
    """``OUT/diagnostics.json`` and ``OUT/diagnostics.md`` for the final checkpoint (skipped when up to date)."""
    from rlaif.critic.diagnostics import diagnostics_lines, run_diagnostics

    final = [(spec, ckpt) for name, spec, ckpt in rows if name == "CriticGPT" and ckpt is not None]
    if not final:
        return
    spec, ckpt = final[0]
    if "train" not in datasets:
        datasets = {"train": InstructionDataset(config.dataset, "train"), **datasets}
    key = {"checkpoint": str(ckpt.resolve()), "step": json.loads((ckpt / "meta.json").read_text())["step"],
           "dataset": str(Path(config.dataset).resolve()), "splits": sorted(datasets),
           "pairs": config.diagnostic_pairs, "version": 4}  # 4: with the free generation's analysis
    path = out / "diagnostics.json"
    if path.exists() and json.loads(path.read_text()).get("key") == key:
        return
    critic = build_critic(spec, lora=True, device=config.device)
    load_trainable(critic, ckpt)
    critic.eval()
    diag = run_diagnostics(critic, datasets, backbone_dir=spec.path if spec.backbone == "compact" else None,
                           records=records, max_pairs=config.diagnostic_pairs, progress=config.progress)
    diag["key"] = key
    atomic_write_text(path, json.dumps(diag, indent=2))
    atomic_write_text(out / "diagnostics.md", "\n".join(diagnostics_lines(diag)) + "\n")
    print("Diagnostics:\n" + "\n".join(diagnostics_lines(diag)))


def run(config: EvaluateCriticConfig) -> dict:
    require_dir("--dataset", config.dataset, "dataset.json", "build it with `rlaif dataset`")
    for r in config.runs:
        require_dir("--runs", r, "critic.json", "pass `rlaif finetune` output directories")
    out = start_run(config)
    if config.threads:
        torch.set_num_threads(config.threads)
    splits = config.splits
    if not splits:
        have = InstructionDataset(config.dataset, "train").manifest["splits"]
        splits = tuple(s for s in TABLE1_COLUMNS if s in have)
    datasets = {s: InstructionDataset(config.dataset, s) for s in splits}
    table: dict = {}
    binary: dict = {}
    both: dict = {}
    direct: dict = {}
    direct_both: dict = {}
    rows = rows_of(config)
    final_records: dict = {}
    for name, spec, ckpt in rows:
        critic = None

        def loaded():
            nonlocal critic
            if critic is None:
                critic = build_critic(spec, lora=ckpt is not None, device=config.device)
                if ckpt is not None:
                    load_trainable(critic, ckpt)
                critic.eval()
            return critic

        table[name], binary[name], both[name], direct[name], direct_both[name] = {}, {}, {}, {}, {}
        for split, ds in datasets.items():
            limit = config.train_max_pairs if split == "train" else config.max_pairs
            path = out / "replies" / _slug(name) / f"{split}.jsonl"
            key = {"checkpoint": str(ckpt.resolve()) if ckpt else spec.path,
                   "step": json.loads((ckpt / "meta.json").read_text())["step"] if ckpt else None,
                   "dataset": str(Path(config.dataset).resolve()), "split": split, "max_pairs": limit,
                   "max_new_tokens": config.max_new_tokens, "records": 2}
            meta_path = path.with_suffix(".key.json")
            if path.exists() and meta_path.exists() and json.loads(meta_path.read_text()) == key:
                records = [json.loads(x) for x in path.read_text().splitlines()]
                if config.both_orders and any("swapped" not in r for r in records):  # extend the cached replies
                    judge_swapped(loaded(), ds, records, batch_size=config.batch_size,
                                  max_new_tokens=config.max_new_tokens, progress=config.progress)
                    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))
            else:  # nothing cached for exactly this checkpoint and protocol
                records = judge_split(loaded(), ds, max_pairs=limit, batch_size=config.batch_size,
                                      max_new_tokens=config.max_new_tokens, both_orders=config.both_orders,
                                      progress=config.progress)
                atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))
                atomic_write_text(meta_path, json.dumps(key, indent=2))
            if config.direct and missing_direct(records):  # the cached replies are extended, not regenerated
                judge_direct(loaded(), ds, records, batch_size=config.batch_size, progress=config.progress)
                atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))
            table[name][split] = score(split, records)
            binary[name][split] = score(split, records, binary=True)
            if config.both_orders:
                both[name][split] = score(split, records, both_orders=True)
            if config.direct:
                direct[name][split] = score(split, records, direct=True)
                if config.both_orders:
                    direct_both[name][split] = score(split, records, direct=True, both_orders=True)
            if name == "CriticGPT":
                final_records[split] = records
    paths = write_table1(out, table)
    atomic_write_text(out / "per_task.json", json.dumps(per_task_scores(datasets, final_records), indent=2))
    if config.diagnostics:
        write_diagnostics(config, out, rows, datasets, final_records)
    bpaths = write_table1(out, binary, "table1_binary")
    print("Free generation (verdict parsed from the reply):\n" + paths["md"].read_text())
    print("Binary verdict (more likely of '1' / '2' after 'Answer:'):\n" + bpaths["md"].read_text())
    result = {"generation": {name: {s: v.to_dict() for s, v in r.items()} for name, r in table.items()},
              "binary": {name: {s: v.to_dict() for s, v in r.items()} for name, r in binary.items()}}
    if config.both_orders:
        opaths = write_table1(out, both, "table1_both_orders")
        print("Binary verdict read in both orders (not the paper's protocol):\n" + opaths["md"].read_text())
        result["both_orders"] = {name: {s: v.to_dict() for s, v in r.items()} for name, r in both.items()}
    if config.direct:
        dpaths = write_table1(out, direct, "table1_direct")
        print("Binary verdict right after the binary judgement prompt:\n" + dpaths["md"].read_text())
        result["direct"] = {name: {s: v.to_dict() for s, v in r.items()} for name, r in direct.items()}
        if config.both_orders:
            write_table1(out, direct_both, "table1_direct_both_orders")
            result["direct_both_orders"] = {name: {s: v.to_dict() for s, v in r.items()}
                                            for name, r in direct_both.items()}
    return result
