"""The paper's fine-tuning of CriticGPT (LoRA + projector on the pairwise critique), resumable and data-parallel.

:func:`finetune_critic` is the loop of ``rlaif finetune`` without its flags:
AdamW with separate LoRA and projector learning rates, linear warm-up then
cosine (``transformers.get_cosine_schedule_with_warmup``, as LLaVA), a global
batch by gradient accumulation over micro-batches with the loss averaged over
the whole batch's answer tokens (so N ``torchrun`` processes make the update of
one), gradient clipping at 1, checkpoints of the trainable weights at the
:data:`FRACTIONS` of training and a resume state every ``save_every`` steps
(safetensors weights, optimiser and schedule loadable with
``weights_only=True``). A SIGKILLed run called again with the same arguments
continues to the weights an uninterrupted one reaches.

Example::

    critic = build_critic(spec)
    train = InstructionDataset("runs/dataset", "train")
    finetune_critic(critic, train, "runs/critic", FinetuneSchedule(epochs=4))
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tqdm.auto import tqdm
from transformers import get_cosine_schedule_with_warmup

from rlaif.critic.checkpoint import load_trainable, save_trainable
from rlaif.critic.data import binary_examples, encode_split, epoch_batches, split_text, take

__all__ = ["FRACTIONS", "FinetuneSchedule", "finetune_critic", "fraction_steps", "make_critic_optimizer", "micro_batches"]

FRACTIONS = (0.125, 0.25, 0.5, 1.0)
"""Shares of training at which the trainable weights are kept (Table 1's rows per checkpoint)."""


@dataclass
class FinetuneSchedule:
    """The optimisation of :func:`finetune_critic` (``rlaif finetune``'s flags of the same names)."""

    epochs: float = 8.0
    batch_size: int = 32
    """Global batch (all processes together)."""
    micro_batch: int = 8
    lr: float = 5e-4
    """Peak learning rate of the LoRA adapters."""
    projector_lr: float = 1e-3
    warmup_ratio: float = 0.03
    weight_decay: float = 0.0
    seed: int = 0
    save_every: int = 10
    """Optimiser steps between resume states."""
    binary_share: float = 0.0
    """Share of the non-tie samples also trained as a binary judgement (the verdict alone after
    :data:`~rlaif.data.templates.BINARY_INSTRUCTION`; :func:`~rlaif.critic.data.binary_examples`), added to the
    epoch beside the full critiques."""
    standardize_features: bool = True
    """Centre / scale the frozen vision features by the training split's statistics (kept with the projector)."""
    device: str = "cpu"
    progress: bool = True


def make_critic_optimizer(critic, schedule: FinetuneSchedule, total_steps: int):
    """AdamW over the LoRA adapters (``lr``) and the other trainable weights, the projector (``projector_lr``),
    and its warm-up + cosine schedule."""
    lora = [p for n, p in critic.named_parameters() if p.requires_grad and ".lora_" in n]
    proj = [p for n, p in critic.named_parameters() if p.requires_grad and ".lora_" not in n]
    opt = torch.optim.AdamW([{"params": lora, "lr": schedule.lr}, {"params": proj, "lr": schedule.projector_lr}],
                            weight_decay=schedule.weight_decay)
    warmup = max(1, int(round(schedule.warmup_ratio * total_steps)))
    return opt, get_cosine_schedule_with_warmup(opt, warmup, total_steps)


def micro_batches(attention_mask: torch.Tensor, size: int) -> list[tuple[list[int], int]]:
    """Split a right-padded batch into micro-batches of ``size`` rows of similar length, each with the length it
    needs: ``[(rows, length), ...]``, longest first.

    The loss of a step is a sum over the answer tokens of all its rows, so grouping rows by length changes only
    the summation order; cutting a micro-batch's padding beyond its longest row changes nothing a causal LM
    computes for the real tokens. With the binary judgements (about 140 tokens) beside the critiques (about
    190) it drops 15% of the padded positions of the cpu preset's epochs.
    """
    lengths = attention_mask.sum(1)
    order = sorted(range(len(lengths)), key=lambda r: (-int(lengths[r]), r))
    return [(order[s:s + size], int(lengths[order[s]])) for s in range(0, len(order), size)]


def fraction_steps(total_steps: int) -> dict[float, int]:
    """The step at which each of :data:`FRACTIONS` is reached."""
    return {f: max(1, int(round(f * total_steps))) for f in FRACTIONS}


def _resume(critic, opt, sched, out: Path, rank: int) -> int:
    """The step of ``out/state`` (weights, optimiser, schedule restored), 0 without one; drops the log lines
    of the steps a kill undid."""
    state_dir = out / "state"
    if not (state_dir / "meta.json").exists():
        return 0
    meta = load_trainable(critic, state_dir)
    opt.load_state_dict(torch.load(state_dir / "optim.pt", weights_only=True))
    sched.load_state_dict(torch.load(state_dir / "sched.pt", weights_only=True))
    step = int(meta["step"])
    if rank == 0 and (out / "loss.jsonl").exists():
        kept = []
        for line in (out / "loss.jsonl").read_text().splitlines():
            try:
                if json.loads(line)["step"] <= step:
                    kept.append(line)
            except (ValueError, KeyError):  # a line cut by the kill
                pass
        (out / "loss.jsonl").write_text("".join(k + "\n" for k in kept))
    if rank == 0:
        print(f"resuming from step {step}", file=sys.stderr)
    return step


def finetune_critic(critic, train, out: str | Path, schedule: FinetuneSchedule, *, rank: int = 0,
                    world: int = 1, name: str = "") -> dict:
    """Fine-tune ``critic``'s trainable weights (LoRA, projector) on the training split ``train``.

    Args:
        critic: a :class:`~rlaif.critic.CriticGPT` with frozen tower and LM (``build_critic``).
        train: the :class:`~rlaif.data.InstructionDataset` training split.
        out: run directory: ``checkpoints/frac_F/``, ``state/`` (resume), ``loss.jsonl``, ``logs/`` (TorchRL CSV).
        schedule: the optimisation.

    Keyword Args:
        rank, world: this process in a ``torch.distributed`` group (initialised by the caller), or 0 and 1.
        name: the critic's name, recorded in the checkpoints' metadata.

    Returns:
        ``total_steps``, ``steps_per_epoch``, ``world_size``, ``seconds_this_process`` and, on rank 0,
        ``final_loss``.
    """
    out = Path(out)
    device = schedule.device
    features = encode_split(critic, train, progress=schedule.progress and rank == 0)
    if schedule.standardize_features:
        critic.projector.set_feature_stats(features)
    prompts, answers = split_text(train)
    sample_of = list(range(len(train)))  # example -> its sample's row of ``features``
    if schedule.binary_share > 0:
        picked, bin_prompts, bin_answers = binary_examples(train, schedule.binary_share, seed=schedule.seed)
        prompts, answers, sample_of = prompts + bin_prompts, answers + bin_answers, sample_of + picked
    steps_per_epoch = len(prompts) // schedule.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"the training split has {len(prompts)} examples, fewer than one batch of "
                         f"{schedule.batch_size}")
    total_steps = max(1, int(round(schedule.epochs * steps_per_epoch)))
    milestones = fraction_steps(total_steps)
    opt, sched = make_critic_optimizer(critic, schedule, total_steps)
    model = torch.nn.parallel.DistributedDataParallel(critic) if world > 1 else critic
    step = _resume(critic, opt, sched, out, rank)
    logger = None
    if rank == 0:
        from torchrl.record.loggers import CSVLogger

        logger = CSVLogger(exp_name="finetune", log_dir=str(out / "logs"))
    bar = tqdm(total=total_steps, initial=step, desc="finetune", disable=not (schedule.progress and rank == 0))
    history_path = out / "loss.jsonl"
    t0 = time.time()
    per_rank = schedule.batch_size // world
    plan: tuple[int, list[list[int]]] = (-1, [])  # (epoch, this rank's batches of it)
    while step < total_steps:
        epoch, within = divmod(step, steps_per_epoch)
        if plan[0] != epoch:
            plan = (epoch, epoch_batches(len(prompts), schedule.batch_size, seed=schedule.seed, epoch=epoch,
                                         rank=rank, world=world, drop_last=True))
        batch = plan[1][within]
        assert len(batch) == per_rank
        # Answer tokens of the whole global batch, so every micro-batch's sum is scaled the same everywhere.
        enc = critic.tokenize(take(prompts, batch), take(answers, batch))
        count = (enc["labels"] != -100).sum().float().to(device)
        if world > 1:
            dist.all_reduce(count)
        opt.zero_grad(set_to_none=True)
        total = torch.zeros((), device=device)
        # Dropout noise from (seed, step, rank) alone: a resumed run draws exactly what an uninterrupted one did.
        torch.manual_seed(schedule.seed * 1_000_003 + step * world + rank)
        micro = micro_batches(enc["attention_mask"], schedule.micro_batch)
        for i, (m, length) in enumerate(micro):
            ctx = model.no_sync() if (world > 1 and i < len(micro) - 1) else contextlib.nullcontext()
            with ctx:
                loss_sum, _ = model(enc["input_ids"][m, :length].to(device),
                                    enc["attention_mask"][m, :length].to(device), enc["labels"][m, :length].to(device),
                                    features[[sample_of[batch[j]] for j in m]].to(device))
                (loss_sum * world / count).backward()  # DDP averages over ranks: * world gives the global mean
            total += loss_sum.detach()
        if world > 1:
            dist.all_reduce(total)
        loss = float((total / count).cpu())
        torch.nn.utils.clip_grad_norm_([p for p in critic.parameters() if p.requires_grad], 1.0)
        opt.step()
        sched.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}")
        if rank == 0:
            logger.log_scalar("loss", loss, step=step)
            logger.log_scalar("lr", sched.get_last_lr()[0], step=step)
            with history_path.open("a") as f:
                f.write(json.dumps({"step": step, "loss": loss}) + "\n")
            meta = {"step": step, "total_steps": total_steps, "epoch": step / steps_per_epoch, "loss": loss,
                    "batch_size": schedule.batch_size, "critic": name}
            for frac, s in milestones.items():
                if s == step:
                    save_trainable(out / "checkpoints" / f"frac_{frac:g}", critic, {**meta, "fraction": frac})
            if step % schedule.save_every == 0 or step == total_steps:
                def extra(tmp: Path) -> None:
                    torch.save(opt.state_dict(), tmp / "optim.pt")
                    torch.save(sched.state_dict(), tmp / "sched.pt")

                save_trainable(out / "state", critic, meta, extra)
    bar.close()
    result = {"total_steps": total_steps, "steps_per_epoch": steps_per_epoch, "world_size": world,
              "seconds_this_process": time.time() - t0}
    if rank == 0:
        lines = [json.loads(x) for x in history_path.read_text().splitlines()] if history_path.exists() else []
        result["final_loss"] = lines[-1]["loss"] if lines else None
    return result
