"""Fitting a reward model to preference labels: one Bradley–Terry epoch, agreement with the ground truth, and
epoch checkpoints that a SIGKILL cannot corrupt. Used by ``rlaif train-reward`` (offline) and by
:class:`~rlaif.reward.OnlineFeedback` (during policy training)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import torch
from tensordict import TensorDictBase

from rlaif.reward.loss import PreferenceLoss
from rlaif.reward.model import RewardModel, load_reward_model, save_reward_model
from rlaif.utils.io import atomic_dir

__all__ = ["preference_epoch", "agreement", "label_agreement", "save_reward_checkpoint", "resume_reward_checkpoint"]


def temporal_crop(pairs: TensorDictBase, frames: int, generator: torch.Generator) -> TensorDictBase:
    """SURF's temporal cropping (Park et al., 2022): each segment of each pair cut to a window of ``frames``
    consecutive frames, its start drawn uniformly and independently of the other segment's. Returns a new
    TensorDict with the windows of every per-step entry of ``segment_i`` (frames, states, actions) and the
    label; segments no longer than ``frames`` are kept whole."""
    out = pairs.select("preference").clone(False)
    for seg in ("segment_0", "segment_1"):
        steps = pairs.get(seg)  # leaves [N, T, ...]
        n, t = next(iter(steps.values(True, True))).shape[:2]
        if t > frames:
            start = torch.randint(0, t - frames + 1, (n, 1), generator=generator)
            rows, cols = torch.arange(n).unsqueeze(1), start + torch.arange(frames)
            steps = steps.apply(lambda x: x[rows, cols], batch_size=[n, frames])
        out.set(seg, steps)
    return out


def preference_epoch(model: RewardModel, optim: torch.optim.Optimizer, pairs: TensorDictBase, *, batch_size: int,
                     generator: torch.Generator, crop: int | None = None) -> dict[str, float]:
    """One pass of :class:`~rlaif.reward.PreferenceLoss` over ``pairs`` in shuffled batches; abstained (NaN)
    labels are dropped. ``crop``: train each batch on :func:`temporal_crop` windows of that many frames (the
    cost of a pass scales with it). Returns the mean loss and the accuracy over the decided labels."""
    if crop is not None and crop < 1:
        raise ValueError(f"crop must be >= 1 frame, got {crop}")
    loss_fn = PreferenceLoss(model)
    data = pairs[~torch.isnan(pairs["preference"])]
    if data.shape[0] == 0:
        raise ValueError("no labelled pairs to train on: every label is abstained")
    losses, correct, decided = [], 0.0, 0
    model.train()
    for idx in torch.randperm(data.shape[0], generator=generator).split(batch_size):
        batch = data[idx] if crop is None else temporal_crop(data[idx], crop, generator)
        metrics = loss_fn(batch)
        optim.zero_grad(set_to_none=True)
        metrics["loss_reward"].backward()
        optim.step()
        losses.append(metrics["loss_reward"].item())
        d = int((batch["preference"] != 0.5).sum())
        if d and not math.isnan(float(metrics["accuracy"])):
            correct += float(metrics["accuracy"]) * d
            decided += d
    model.eval()
    return {"loss": sum(losses) / len(losses), "accuracy": correct / decided if decided else float("nan")}


@torch.no_grad()
def agreement(model: RewardModel, pairs: TensorDictBase, truth: torch.Tensor, chunk: int = 64) -> float:
    """Share of the pairs the ground truth decides whose order the model's segment returns (ensemble mean) get
    right; NaN when it decides none."""
    decided = (truth != 0.5).nonzero().squeeze(1)
    if not decided.numel():
        return float("nan")
    right = 0
    for part in decided.split(chunk):
        sub = pairs[part]
        r0 = model.predict(model.input_of(sub["segment_0"])).squeeze(-1).sum(-1)
        r1 = model.predict(model.input_of(sub["segment_1"])).squeeze(-1).sum(-1)
        right += int(((r1 > r0).float() == truth[part]).sum())
    return right / decided.numel()


def label_agreement(labels: torch.Tensor, abstained: torch.Tensor, truth: torch.Tensor) -> dict:
    """How a teacher's labels compare with the ground truth on the pairs the truth decides.

    ``agreement`` counts the teacher's "comparable" (0.5) as a miss; ``agreement_where_both_decide`` leaves
    those pairs out (ties carry no direction, so a reward model learns from the decided labels). A soft label
    (a probability) counts by its direction.
    """
    labels = torch.where(labels == 0.5, labels, (labels > 0.5).float())
    decided = ~abstained & (truth != 0.5)
    both = decided & (labels != 0.5)

    def share(mask: torch.Tensor) -> float | None:
        return float((labels[mask] == truth[mask]).float().mean()) if bool(mask.any()) else None

    return {"agreement": share(decided), "agreement_where_both_decide": share(both),
            "ties_on_decided": int((decided & (labels == 0.5)).sum()), "decided": int(decided.sum())}


def save_reward_checkpoint(root: str | Path, epoch: int, model: RewardModel, optim: torch.optim.Optimizer,
                           history: list[dict]) -> Path:
    """Write ``root/epoch_XXXX`` whole (temporary directory, then a rename) and drop older ones."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"epoch_{epoch:04d}"

    def write(tmp: Path) -> None:
        save_reward_model(tmp, model)
        torch.save(optim.state_dict(), tmp / "optimizer.pt")
        (tmp / "state.json").write_text(json.dumps({"epoch": epoch, "history": history}))

    atomic_dir(final, write)
    for old in root.glob("epoch_????"):
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def resume_reward_checkpoint(root: str | Path, model: RewardModel,
                             optim: torch.optim.Optimizer) -> tuple[int, list[dict]]:
    """Load the last complete ``root/epoch_XXXX`` into ``model`` and ``optim`` (no pickle); returns the next epoch
    and the history so far, ``(0, [])`` when there is none."""
    done = sorted(p for p in Path(root).glob("epoch_????") if (p / "state.json").exists())
    if not done:
        return 0, []
    state = json.loads((done[-1] / "state.json").read_text())
    model.load_state_dict(load_reward_model(done[-1]).state_dict())
    optim.load_state_dict(torch.load(done[-1] / "optimizer.pt", weights_only=True))
    return state["epoch"] + 1, state["history"]
