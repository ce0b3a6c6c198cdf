"""Building the compact backbone of :mod:`rlaif.critic.compact` from a dataset's training split, in one call."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import torch

from rlaif.critic.compact import (
    FRAME_WORDS, CompactConfig, CompactVisionEncoder, VisionEnsemble, VisionHead, build_compact_lm, evaluate_vision,
    lm_pretraining_text, pretrain_lm, pretrain_multimodal, pretrain_vision, save_compact_backbone, train_tokenizer,
    vision_targets, weights_for,
)
from rlaif.critic.data import encode_split
from rlaif.critic.model import CriticGPT, VideoProjector, mlp2x_gelu
from rlaif.utils.io import atomic_dir

__all__ = ["BackboneRecipe", "build_compact_backbone", "check_extra_vision_stores", "extra_vision_episodes",
           "fitted_pairs", "vision_refused_tasks", "VIEW_FREE"]


@dataclass
class BackboneRecipe:
    """How the compact backbone is built (``rlaif finetune``'s compact fields, documented there)."""

    sizes: CompactConfig = field(default_factory=CompactConfig)
    seed: int = 0
    lm_steps: int = 400
    vision_steps: int = 1500
    vision_weighting: str = "rule"
    vision_holdout: float = 0.1
    vision_colour: float = 0.0
    vision_extra_stores: tuple[str, ...] = ()
    vision_centre: bool = False
    vision_adversary: float = 0.0
    vision_members: int = 1
    vision_pairs: float = 0.0
    tokens_per_frame: int = 1
    lm_transcript: bool = True
    mm_steps: int = 500
    mm_align: float = 1.0
    mm_train_lm: bool = False


VIEW_FREE = ("camera",)
"""Recording settings an extra vision store may differ in from the dataset's store: another camera is another view
of the same kind of frames (same size, stride and action repeat)."""


def check_extra_vision_stores(roots, settings: dict, refuse: Iterable[str]) -> list[tuple[object, list]]:
    """Open the trajectory stores ``roots`` and check, before any work, that they were recorded like the
    dataset's store (``settings``: image size, frame stride, action repeat; the camera may differ, see
    :data:`VIEW_FREE`) and hold none of the tasks in ``refuse`` (the dataset's test tasks and the registry's).
    Returns ``(store, episode metas)`` per root; raises ``ValueError`` saying what is wrong and what to do."""
    from rlaif.collect import TrajectoryStore

    refuse, out = set(refuse), []
    for root in roots:
        try:
            store = TrajectoryStore(root)
        except FileNotFoundError as exc:
            raise ValueError(f"extra vision store {root}: {exc}; record it with `rlaif collect`") from exc
        diff = {k: (settings.get(k), store.settings.get(k)) for k in sorted(set(settings) | set(store.settings))
                if k not in VIEW_FREE and settings.get(k) != store.settings.get(k)}
        if diff:
            raise ValueError(f"extra vision store {root} was recorded with other settings than the dataset's "
                             f"store (dataset, extra): {diff}; record it with the same image size, frame stride "
                             "and action repeat (the camera may differ)")
        metas = store.metas()
        bad = sorted({m.task for m in metas} & refuse)
        if bad:
            raise ValueError(f"extra vision store {root} holds test tasks {bad}: the critic is scored on them, "
                             "so its vision encoder must not see them; record the extra store without them")
        out.append((store, metas))
    return out


def extra_vision_episodes(roots, settings: dict, refuse: Iterable[str], *, own_tasks: Iterable[str] = (),
                          fitted: Iterable[str] = ()) -> tuple[list, list[str]]:
    """The episodes of the stores ``roots`` that join the vision pretraining, and their tasks, checked by
    :func:`check_extra_vision_stores`: frames only (no pairs, no text). The encoder may see other tasks, the way
    CLIP saw other images; never the tasks the critic is scored on.

    An extra store may also hold the dataset's own tasks (``own_tasks``), typically the same episodes seen from
    another camera (episode ids derive from the collection seed, task and index). Of those tasks only the
    episodes whose id is in ``fitted`` (the training episodes the vision stage fits) are taken: another view of
    a held-out or evaluation episode would leak it into the features its checks read."""
    own, fitted = set(own_tasks), set(fitted)
    checked = check_extra_vision_stores(roots, settings, refuse)
    keep = [(store, m) for store, metas in checked for m in metas if m.task not in own or m.episode_id in fitted]
    return [store.load(m.episode_id) for store, m in keep], [m.task for _, m in keep]


def vision_refused_tasks(train) -> set[str]:
    """Tasks no extra vision store may hold: the registry's test tasks and the dataset's test split."""
    from rlaif.envs.tasks import TEST_TASKS

    return set(TEST_TASKS) | set(train.manifest["config"].get("test_tasks", []))


def fitted_pairs(train, fitted: Iterable[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """The training split's decided pairs whose two episodes are both among ``fitted`` (the vision pretraining's
    episodes, so that its held-out episodes stay unseen): uint8 frames ``(P, 2, K, 3, H, W)`` and verdicts ``(P,)``
    in {1, 2}, for :func:`~rlaif.critic.compact.pretrain_vision`'s ``pairs``."""
    fitted = set(fitted)
    keep = [i for i, e in enumerate(train.entries) if e["verdict"] != 0 and all(x in fitted for x in e["episodes"])]
    if not keep:
        raise ValueError("no decided training pair has both its episodes in the vision pretraining; "
                         "lower --vision-holdout or build the dataset with more pairs")
    return (torch.stack([train[i]["frames"] for i in keep]),
            torch.tensor([int(train.entries[i]["verdict"]) for i in keep]))


def build_compact_backbone(train, path: str | Path, recipe: BackboneRecipe, *, progress: bool = True) -> Path:
    """Tokenizer, LM (text pretraining), vision encoder (god's-eye pretraining) and stage-1 projector from the
    training split ``train`` (an :class:`~rlaif.data.InstructionDataset`) alone, written atomically to ``path``
    with ``backbone.json`` (the losses and the held-out checks of every stage)."""
    path = Path(path)
    from rlaif.collect import TrajectoryStore

    torch.manual_seed(recipe.seed)
    texts = lm_pretraining_text(train.entries,
                                transcript_tokens_per_frame=recipe.tokens_per_frame if recipe.lm_transcript else 0)
    sizes = recipe.sizes
    tokenizer = train_tokenizer(texts, vocab_size=sizes.vocab_size,
                                extra_tokens=FRAME_WORDS if recipe.lm_transcript else ())
    lm = build_compact_lm(tokenizer, sizes)
    lm_losses = pretrain_lm(lm, tokenizer, texts, steps=recipe.lm_steps, seed=recipe.seed, progress=progress)
    store = TrajectoryStore(train.manifest["store"]["root"])
    episode_ids = sorted({e for entry in train.entries for e in entry["episodes"]})  # training split only
    frames, targets, owner = vision_targets((store.load(e) for e in episode_ids), with_episode=True)
    g = torch.Generator().manual_seed(recipe.seed)
    n_held = int(round(recipe.vision_holdout * len(episode_ids)))
    held = torch.zeros(len(episode_ids), dtype=torch.bool)
    held[torch.randperm(len(episode_ids), generator=g)[:n_held]] = True
    fit = ~held[owner]
    tasks = [store.meta(e).task for e in episode_ids]
    owner_task = [tasks[o] for o in owner.tolist()]
    if recipe.vision_extra_stores:
        own = {m.task for m in store.metas()}  # every task of the dataset's store, its evaluation sets' too
        fitted_ids = [e for e, h in zip(episode_ids, held.tolist()) if not h]
        episodes, extra_tasks = extra_vision_episodes(recipe.vision_extra_stores, store.settings,
                                                      vision_refused_tasks(train), own_tasks=own, fitted=fitted_ids)
        extra_frames, extra_targets, extra_owner = vision_targets(episodes, with_episode=True)
        frames, targets = torch.cat([frames, extra_frames]), torch.cat([targets, extra_targets])
        fit = torch.cat([fit, torch.ones(len(extra_frames), dtype=torch.bool)])
        owner_task += [extra_tasks[o] for o in extra_owner.tolist()]
    index = {t: i for i, t in enumerate(sorted(set(owner_task)))}
    groups = torch.tensor([index[t] for t in owner_task])  # each frame's task
    weights = weights_for(recipe.vision_weighting, targets.shape[1])
    pairs = None
    if recipe.vision_pairs:  # the critic's own question (Bradley–Terry on the verdict) joins the pretraining
        pairs = fitted_pairs(train, (e for e, h in zip(episode_ids, held.tolist()) if not h))
    members, heads, member_checks = [], [], []
    for j in range(recipe.vision_members):  # member j from seed + 1000 j; one member is the plain encoder
        member = CompactVisionEncoder(channels=sizes.vision_channels, dim=sizes.vision_dim)
        curve, member_head = pretrain_vision(member, frames[fit], targets[fit], steps=recipe.vision_steps,
                                             seed=recipe.seed + 1000 * j, weights=weights,
                                             colour=recipe.vision_colour, groups=groups[fit],
                                             centre_groups=recipe.vision_centre, adversary=recipe.vision_adversary,
                                             pairs=pairs, pair_weight=recipe.vision_pairs, progress=progress)
        vision_losses = curve if j == 0 else [a + b for a, b in zip(vision_losses, curve)]
        members.append(member)
        heads.append(member_head)
        if n_held and recipe.vision_members > 1:
            member_checks.append(evaluate_vision(member, member_head, frames[~fit], targets[~fit]))
    vision_losses = [x / len(members) for x in vision_losses]
    encoder = members[0] if len(members) == 1 else VisionEnsemble(members)
    head = heads[0] if len(heads) == 1 else VisionHead.average(heads)
    vision_check = evaluate_vision(encoder, head, frames[~fit], targets[~fit]) if n_held else {}
    # Stage 1 (LLaVA's pretraining): the projector learns to read both trajectories' video tokens on captions.
    projector = VideoProjector(mlp2x_gelu(encoder.hidden_size, lm.config.hidden_size), lm.config.hidden_size,
                               tokens_per_frame=recipe.tokens_per_frame,
                               init_std=float(lm.get_input_embeddings().weight.detach().std()))
    stage1 = CriticGPT(encoder, projector, lm, tokenizer, lora=None)
    features = encode_split(stage1, train, progress=progress)
    projector.set_feature_stats(features)
    mm = pretrain_multimodal(stage1, features, train.entries, steps=recipe.mm_steps, seed=recipe.seed,
                             train_lm=recipe.mm_train_lm, progress=progress,
                             align_weight=recipe.mm_align if recipe.lm_transcript else 0.0)
    tail = lambda xs: sum(xs[-50:]) / len(xs[-50:])  # noqa: E731
    summary = {"recipe": asdict(recipe), "lm_loss_first": lm_losses[0], "lm_loss_last": tail(lm_losses),
               "vision_loss_first": vision_losses[0], "vision_loss_last": tail(vision_losses),
               "vision_heldout": {"episodes": n_held, **vision_check},
               "vision_heldout_members": member_checks,
               "caption_loss_first": mm["losses"][0] if mm["losses"] else None,
               "caption_loss_last": tail(mm["losses"]) if mm["losses"] else None,
               "caption_check_loss_own_video": mm["check_loss_own_video"],
               "caption_check_loss_swapped_video": mm["check_loss_swapped_video"],
               "caption_check_loss_other_video": mm["check_loss_other_video"], "captions": mm["captions"],
               "stage1_check_align_loss": mm["check_align_loss"],
               "stage1_train_lm": mm["train_lm"],
               "vision_frames": int(fit.sum()), "vision_pairs": 0 if pairs is None else len(pairs[1]),
               "vision_episodes": len(episode_ids) - n_held, "lm_texts": len(texts),
               "vocab": len(tokenizer), "sizes": sizes.__dict__}

    def write(tmp: Path) -> None:
        save_compact_backbone(tmp, encoder, lm, tokenizer, projector=projector, head=head)
        (tmp / "backbone.json").write_text(json.dumps(summary, indent=2))

    atomic_dir(path, write)
    return path
