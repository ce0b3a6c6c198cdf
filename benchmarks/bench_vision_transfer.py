"""How well the compact critic's vision encoder transfers to tasks it never saw, per pretraining variant.

The critic's diagnostics locate its Test loss in vision transfer (the success
head's balanced accuracy and the linear probe drop from training to test
tasks). This benchmark measures that stage alone, without touching the test
tasks: it pretrains the encoder on the training split of a *validation*
dataset (14 training tasks; the other 2 training tasks form its ``test``
split, built with ``rlaif dataset --train-tasks ... --test-tasks ...``) and
scores, per variant,

- the vision head on held-out episodes of the 14 tasks and on the 2 held-out
  tasks' episodes (success balanced accuracy, progress R^2);
- the linear Bradley–Terry probe of the critic's diagnostics (frozen pooled
  features, trajectory 2 minus trajectory 1) on the training pairs, the
  held-out tasks' pairs and every per-task set.

The named baseline is ``preset``, the cpu preset's vision pretraining: since 2026-12-18
500 steps, positions weighting, targets centred per task. Older committed files name
the recipe of their day ``preset`` (``vision_transfer_steps.json`` / ``_objective.json``
the 1500-step rule-weighted one; ``_aux``, ``_size*`` and ``_ens_*``, of 2026-12-15 to
2026-12-17, the 500-step rule-weighted one, now ``rule``); each record says its settings. The
``ratio`` columns are each variant's held-out-task probe accuracy and success
balanced accuracy over the baseline's, from the same run.

``--encoder-tasks`` / ``--probe-tasks`` restrict the encoder's pretraining episodes / the probe's training pairs
to some of the training tasks (the same held-out tasks are scored): which of the two needs more tasks. Each
variant's pretrained encoders are kept under ``--work``/encoders, keyed by every setting but the probe's, so the
probe-only controls (``--probe-tasks``, ``--probe-pairs``: the task count at a fixed pair count) and the variants
that only read the features otherwise (``preset-grid2``) pretrain nothing after the first run of a fold and seed.

    python benchmarks/bench_vision_transfer.py --dataset runs/ds_val [--variants preset,steps6000]
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import rlaif  # noqa: F401,E402
import torch  # noqa: E402
from _common import PROBE_DECAY, print_table, probe_decay_arg, write_json  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402
from tqdm import tqdm  # noqa: E402

from rlaif.collect import TrajectoryStore  # noqa: E402
from rlaif.critic.compact import (  # noqa: E402
    CompactVisionEncoder, evaluate_vision, pretrain_vision, vision_targets, weights_for,
)
from rlaif.critic.backbone import extra_vision_episodes, fitted_pairs  # noqa: E402
from rlaif.critic.diagnostics import feature_probe, select_probe_decay, state_pair_features  # noqa: E402
from rlaif.data.dataset import InstructionDataset  # noqa: E402
from rlaif.envs.tasks import TEST_TASKS  # noqa: E402

VARIANTS = {
    "preset": {"steps": 500, "weighting": "positions", "centre": True},
    "rule": {"steps": 500},
    "preset250": {"steps": 250, "weighting": "positions", "centre": True},
    "preset1000": {"steps": 1000, "weighting": "positions", "centre": True},
    "steps1500": {"steps": 1500},
    "steps6000": {"steps": 6000},
    "uniform": {"steps": 1500, "weighting": "uniform"},
    "wide": {"steps": 1500, "channels": 64},
    "random": {"steps": 0},
    "colour": {"steps": 500, "colour": 0.5},
    "colour1500": {"steps": 1500, "colour": 0.5},
    "aux": {"steps": 500, "extra": True},
    "aux1500": {"steps": 1500, "extra": True},
    "aux3000": {"steps": 3000, "extra": True},
    "aux1500-colour": {"steps": 1500, "extra": True, "colour": 0.5},
    "centred": {"steps": 500, "centre": True},
    "centred1500": {"steps": 1500, "centre": True},
    "adv": {"steps": 500, "adversary": 1.0},
    "adv1500": {"steps": 1500, "adversary": 1.0},
    "centred-adv1500": {"steps": 1500, "centre": True, "adversary": 1.0},
    "ema": {"steps": 500, "ema": 0.99},
    "px96": {"steps": 500, "size": 96},
    "preset-px96": {"steps": 500, "weighting": "positions", "centre": True, "size": 96},
    "px128": {"steps": 500, "size": 128},
    "px128-centred": {"steps": 500, "size": 128, "centre": True},
    "positions": {"steps": 500, "weighting": "positions"},
    "ens3": {"steps": 500, "members": 3},
    "ens3-centred": {"steps": 500, "members": 3, "centre": True},
    "preset-views": {"steps": 500, "weighting": "positions", "centre": True, "extra": True},
    "preset-views1000": {"steps": 1000, "weighting": "positions", "centre": True, "extra": True},
    "preset-wide": {"steps": 500, "weighting": "positions", "centre": True, "channels": 64},
    "preset-bt": {"steps": 500, "weighting": "positions", "centre": True, "pairs": 1.0},
    "preset-bt3": {"steps": 500, "weighting": "positions", "centre": True, "pairs": 3.0},
    "preset-bt1000": {"steps": 1000, "weighting": "positions", "centre": True, "pairs": 1.0},
    "preset-crop32": {"steps": 500, "weighting": "positions", "centre": True, "crop": 32},
    "preset-crop64": {"steps": 500, "weighting": "positions", "centre": True, "crop": 64},
    "preset-crop48": {"steps": 500, "weighting": "positions", "centre": True, "crop": 48},
    "preset-grid2": {"steps": 500, "weighting": "positions", "centre": True, "grid": 2},
    "preset-agnostic": {"steps": 500, "weighting": "positions", "centre": True, "agnostic": True},
    "preset-diff": {"steps": 500, "weighting": "positions", "centre": True, "diff": "first"},
    "preset-dr": {"steps": 500, "weighting": "positions", "centre": True, "appearance": True},
    "preset-seg": {"steps": 500, "weighting": "positions", "centre": True, "segments": 1.0},
}
"""Vision pretraining variants: steps, loss weighting ('rule' or 'uniform'), first-stage channels, colour
augmentation strength, ``extra``: the frames of ``--extra-stores`` join the pretraining (other tasks, or
other cameras' views of the same training episodes: ``preset-views``), ``centre``: targets
centred per task, ``adversary``: the weight of a gradient-reversed task classifier (the success head's
figures of a ``centre`` variant are relative to each task's mean, so only its probe columns compare), ``ema``: the
returned encoder is the moving average of its iterates with that decay, ``size``:
the frame side every frame is area-resized to, for pretraining and probe alike (default 64, the cpu preset's;
a larger size needs a dataset whose store was recorded at least that large, e.g. ``--image-size 128``),
``weighting: positions``: the hand, gripper and object positions (the same robot in every task) weighted 4x and
success and progress 1x, the rule weighting turned round; ``members``: that many encoders pretrained with
different seeds (``seed + 1000 * j``), their pooled features concatenated for the probe and their heads' figures
averaged (a seed ensemble, against the vision stage's seed spread); ``pairs``: the weight of a Bradley–Terry
objective on the training pairs whose two episodes are both fitted (``pretrain_vision(pairs=...)``: the critic's
own question joins the pretraining; the probe is still fitted afresh on the frozen features); ``crop``: a second
view of every frame, the ``crop x crop`` window of the stored frame (at the store's resolution) centred on the
gripper (the observation's hand position projected by the camera's matrix, ``MetaWorldEnv.camera_matrix``), resized
to ``size`` like the whole frame: the encoder is pretrained on both views with the frame's targets, and the probe
reads both views' pooled features side by side (a store of 64 px makes the window an enlargement; one of 128 px
gives it twice the detail); ``grid``: the probe reads each view's features average-pooled on a ``grid x grid``
layout of the frame instead of one token (spatial tokens); ``agnostic``: task-agnostic targets in place of two
task-bound ones: the object's displacement from its episode's first frame (xyz) instead of its position, and the
hand-object distance instead of the unscaled reward (progress, contact and success stay); ``diff: first``: a
second view of every frame, its difference from the first frame (of its episode in pretraining, of its segment's
shown frames for the probe; :func:`difference_frames`): on the static background, what moved; ``appearance``:
render-time domain randomisation, the encoder pretrained and the probe fitted on ``--appearance-store``'s frames of
the same training episodes (recorded with ``rlaif collect --appearance``), the held-out tasks read as rendered;
``segments``: MuJoCo segmentation as auxiliary targets on the training tasks only: each pretraining frame's layout
(the shares of a ``G x G`` grid's cells showing the arm, the task's bodies and its goal markers, from a store
recorded with ``rlaif collect --segmentation G``) joins its targets, those columns weighing that many times
:data:`SEGMENT_WEIGHT` in all; the probe is unchanged."""

SEGMENT_WEIGHT = 8.0
"""The loss weight of a ``segments`` variant's layout columns together at weight 1 (two of the positions
weighting's position targets)."""

DEFAULT_SIZE = 64


def resize(frames: torch.Tensor, size: int, *, upscale: bool = False) -> torch.Tensor:
    """uint8 ``(..., 3, H, W)`` -> ``(..., 3, size, size)`` by area averaging (the frames unchanged at that size);
    ``upscale``: frames smaller than ``size`` are enlarged bilinearly (a crop shown at the whole frame's size)."""
    h, w = frames.shape[-2:]
    if (h, w) == (size, size):
        return frames
    if upscale and size > max(h, w):
        lead = frames.shape[:-3]
        x = torch.nn.functional.interpolate(frames.reshape(-1, *frames.shape[-3:]).float(), size=(size, size),
                                            mode="bilinear", align_corners=False)
        return x.round().clamp(0, 255).to(torch.uint8).reshape(*lead, 3, size, size)
    if size > min(h, w):
        raise SystemExit(f"frames of {h}x{w} cannot be shown at {size} px: collect the store with "
                         f"`rlaif collect --image-size {size}` (or larger) and rebuild the dataset")
    lead = frames.shape[:-3]
    out = []
    flat = frames.reshape(-1, *frames.shape[-3:])
    for i in range(0, len(flat), 4096):
        x = torch.nn.functional.interpolate(flat[i:i + 4096].float(), size=(size, size), mode="area")
        out.append(x.round().clamp(0, 255).to(torch.uint8))
    return torch.cat(out).reshape(*lead, 3, size, size)


def load_validation(path: str, parser: argparse.ArgumentParser):
    """A validation dataset's ``(config, splits, {split: InstructionDataset}, its TrajectoryStore)``."""
    if not os.path.exists(os.path.join(path, "dataset.json")):
        parser.error(f"{path} has no dataset.json: build a validation dataset with `rlaif dataset` first")
    meta = json.loads(open(os.path.join(path, "dataset.json")).read())["config"]
    splits = ["train", "test", *meta.get("per_task_sets", [])]
    data = {s: InstructionDataset(path, s, check_videos=False) for s in splits}
    return meta, splits, data, TrajectoryStore(data["train"].manifest["store"]["root"])


def heldout_mask(n: int, share: float, seed: int) -> torch.Tensor:
    """Which of ``n`` training episodes are held out of the pretraining (the same draw for a seed everywhere)."""
    held = torch.zeros(n, dtype=torch.bool)
    held[torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:int(round(share * n))]] = True
    return held


def episodes_of(ds: InstructionDataset) -> list[str]:
    return sorted({e for entry in ds.entries for e in entry["episodes"]})


HAND = slice(8, 11)
"""The hand's xyz among :data:`~rlaif.critic.compact.VISION_TARGETS`' columns."""
TCP_OFFSET = (0.0, 0.0, -0.045)
"""The fingertips' centre from the observation's hand position (Meta-World's gripper always points down; measured
``tcp_center - hand`` on reach: 4.5 cm below): the crops are centred there."""


def hand_of_pairs(ds: InstructionDataset, store) -> torch.Tensor:
    """The hand's xyz ``(N, 2, K, 3)`` at every shown frame of the dataset's pairs, from the store's observations
    (the state a frame at absolute step ``t`` shows is observation ``t``: the reset's for 0)."""
    return state_pair_features(ds, store, ("hand_x", "hand_y", "hand_z"))[:, :, :, 0].double()


def pairs_from_store(ds: InstructionDataset, store) -> torch.Tensor:
    """The frames ``(N, 2, K, 3, H, W)`` of the dataset's pairs gathered from ``store`` at the pairs' shown steps:
    the same episodes recorded another way (e.g. ``rlaif collect --appearance``)."""
    cache, out = {}, []
    for e in ds.entries:
        both = []
        for eid, start, shown in zip(e["episodes"], e["starts"], e["shown"]):
            if eid not in cache:
                if len(cache) > 64:
                    cache.clear()
                frames = store.load(eid)["frames"]
                cache[eid] = (frames["pixels"], {s: i for i, s in enumerate(frames["step"].tolist())})
            pixels, index = cache[eid]
            both.append(pixels[[index[start + t] for t in shown["steps"]]])
        out.append(torch.stack(both))
    return torch.stack(out)


_RECORDING_EXTRAS = ("appearance", "camera_jitter", "segmentation")
"""Store settings that change what is recorded beside the episodes, not the episodes."""


def same_episodes_store(flag: str, path: str, store, train_ids: list[str], parser: argparse.ArgumentParser,
                        need: str):
    """A store of the dataset store's training episodes recorded with the same camera, size and stride and with
    the setting ``need`` (``appearance``: domain randomisation, ``segmentation``: the frames' layout); refused
    unless every training episode is there with the same length and return (the same states)."""
    other = TrajectoryStore(path)
    base = lambda st: {k: v for k, v in st.items() if k not in _RECORDING_EXTRAS}  # noqa: E731
    if not other.settings.get(need) or base(other.settings) != base(store.settings):
        parser.error(f"{flag} {path}: recorded with {other.settings}; it needs the dataset store's settings "
                     f"{base(store.settings)} and --{need} (`rlaif collect --{need} ...` with the same tasks, "
                     "episodes, qualities and seed)")
    have = set(other.episode_ids())
    for eid in train_ids:
        a, b = store.meta(eid), other.meta(eid) if eid in have else None
        if b is None or (a.num_steps, a.episode_return) != (b.num_steps, b.episode_return):
            parser.error(f"{flag} {path}: episode {eid} is {'missing' if b is None else 'another'} there; "
                         "collect it with the dataset store's tasks, episodes, qualities and seed")
    return other


def segment_targets(store, ids: list[str]) -> torch.Tensor:
    """The layout columns of every frame :func:`~rlaif.critic.compact.vision_targets` gives for ``ids`` (the
    reset frame dropped): ``(N, 3 G^2)`` shares in ``[0, 1]``."""
    out = []
    for eid in ids:
        frames = store.load(eid)["frames"]
        keep = frames["step"] > 0
        out.append(frames["segments"][keep].flatten(1).float() / 255.0)
    return torch.cat(out)


def difference_frames(frames: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """uint8 ``frames - reference`` halved and centred on 128 (unchanged pixels grey): on Meta-World's static
    background only what moved since the reference remains."""
    return ((frames.short() - reference.short()) // 2 + 128).clamp(0, 255).to(torch.uint8)


def first_frames(owner: torch.Tensor) -> torch.Tensor:
    """For frames in episode order with ``owner`` (each frame's episode number): the index of each frame's
    episode's first frame."""
    first = torch.zeros(int(owner.max()) + 1, dtype=torch.long)
    first.scatter_reduce_(0, owner.long(), torch.arange(len(owner)), reduce="amin", include_self=False)
    return first[owner.long()]


def views(frames: torch.Tensor, hand: torch.Tensor | None, v: dict, size: int, matrix,
          reference: torch.Tensor | None = None) -> list[torch.Tensor]:
    """The frames as the variant's encoder sees them: the whole frame resized to ``size``, with ``crop`` the
    window around the projected hand (``hand``: xyz per frame) resized to ``size`` too, and with ``diff`` the
    :func:`difference_frames` from ``reference`` (one per frame, or broadcast to them) resized likewise."""
    out = [resize(frames, size)]
    if v.get("crop"):
        from rlaif.envs import project_points
        from rlaif.utils.image import crop_around

        centres = torch.from_numpy(project_points(matrix, hand.numpy() + TCP_OFFSET))
        out.append(resize(crop_around(frames, centres, v["crop"]), size, upscale=True))
    if v.get("diff"):
        out.append(resize(difference_frames(frames, reference), size))
    return out


OBJ, UNSCALED = slice(12, 15), 7
"""The object's xyz and the unscaled reward among the targets' columns (replaced by ``agnostic``)."""


def agnostic_targets(targets: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
    """``targets`` with the object's position replaced by its displacement from the first frame of its episode
    (``owner``: each frame's episode number, frames in episode order) and the unscaled reward by the hand-object
    distance: what means the same in every task."""
    out = targets.clone()
    out[:, OBJ] = targets[:, OBJ] - targets[first_frames(owner), OBJ]
    out[:, UNSCALED] = (targets[:, HAND] - targets[:, OBJ]).norm(dim=1)
    return out


@torch.no_grad()
def pair_features(encoder: CompactVisionEncoder, frames: torch.Tensor, batch: int = 512, head=None,
                  grid: int = 1) -> torch.Tensor:
    """``(N, 2, K, 3, H, W)`` uint8 -> ``(N, 2, K, 1, C)`` pooled features (the probe's input layout); with a
    :class:`~rlaif.critic.compact.VisionHead` ``head``, its standardised predictions of the targets instead;
    ``grid > 1``: the features average-pooled on a ``grid x grid`` layout, ``grid ** 2 * C`` numbers a frame."""
    flat = frames.flatten(0, 2)
    read = (lambda x: x) if head is None else head

    def pool(x: torch.Tensor) -> torch.Tensor:  # (n, h, w, C)
        if grid == 1:
            return x.mean((1, 2))
        return torch.nn.functional.adaptive_avg_pool2d(x.permute(0, 3, 1, 2), grid).flatten(1)

    out = torch.cat([read(pool(encoder(flat[i:i + batch]))) for i in range(0, len(flat), batch)])
    return out.reshape(*frames.shape[:3], 1, -1)


HOLDOUT = 0.1
"""The share of the training episodes held out of the pretraining (``--holdout``'s default)."""
PROBE_FIELDS = ("probe_tasks", "probe_pairs", "probe_decay")
"""Settings of a run that only the probe reads: runs that differ in them share their pretrained encoders."""
READER_FIELDS = ("grid",)
"""Variant settings that only change how the frozen features are read (pooled on a grid): likewise shared."""


def dataset_digest(path: str) -> str:
    """A digest of a dataset's manifest and split files: a dataset rebuilt at the same path (e.g. a fold rebuilt
    after its store grew) is another dataset, whose records and kept encoders are not reused."""
    manifest = Path(path) / "dataset.json"
    h = hashlib.sha256(manifest.read_bytes())
    for split in json.loads(manifest.read_text())["splits"]:
        h.update((Path(path) / f"{split}.json").read_bytes())
    return h.hexdigest()[:16]


def pretraining_key(dataset: str, extra_stores, encoder_tasks, seed: int, holdout: float, appearance_store: str = "",
                    segment_store: str = "") -> dict:
    """The settings a run's pretrained encoders depend on, beside its variant's (the run's record key less the
    probe's :data:`PROBE_FIELDS`): the dataset by path and content (:func:`dataset_digest`)."""
    return {"dataset": os.path.abspath(dataset), "dataset_digest": dataset_digest(dataset),
            "extra_stores": [os.path.abspath(r) for r in extra_stores],
            "encoder_tasks": sorted(encoder_tasks), "seed": seed, "holdout": holdout,
            **({"appearance_store": os.path.abspath(appearance_store)} if appearance_store else {}),
            **({"segment_store": os.path.abspath(segment_store)} if segment_store else {})}


def features_file(stem: str, variant: dict) -> str:
    """Where a run keeps the frozen pair features of its encoders (``stem``: :func:`encoder_cache`) as ``variant``
    reads them: :func:`probe_features` refits the probe from them without loading a frame."""
    return f"{stem}_grid{variant.get('grid', 1)}.features.safetensors"


def encoder_cache(work: str, key: dict, variant: dict) -> str:
    """The path stem (``.safetensors`` + ``.json``) of ``variant``'s pretrained encoders under ``key``, less what
    only the probe reads (:data:`PROBE_FIELDS`, :data:`READER_FIELDS`): the probe-only controls (``--probe-tasks``,
    ``--probe-pairs``) and the readers (``preset-grid2``) read the encoders pretrained once."""
    from rlaif.critic import compact
    from rlaif.utils.image import crop_around

    pretraining = {k: v for k, v in key.items() if k not in PROBE_FIELDS}
    encoder = {k: v for k, v in variant.items() if k not in READER_FIELDS}
    # and the code that pretrains and feeds it: an edit there starts a new cache
    code = "".join(inspect.getsource(f) for f in (compact, views, resize, agnostic_targets, crop_around))
    digest = hashlib.sha256(json.dumps([pretraining, encoder, code], sort_keys=True).encode()).hexdigest()[:16]
    return os.path.join(work, "encoders", digest)


def load_encoders(stem: str, variant: dict) -> tuple[list[CompactVisionEncoder], list, float] | None:
    """The cached members, their checks and pretraining seconds; ``None`` when not cached (the JSON is written
    last, so a cache cut by a kill reads as absent)."""
    if not os.path.exists(stem + ".json"):
        return None
    meta = json.load(open(stem + ".json"))
    weights = load_file(stem + ".safetensors")
    members = []
    for j in range(meta["members"]):
        encoder = CompactVisionEncoder(channels=variant.get("channels", 32), dim=128)
        encoder.load_state_dict({k.split(".", 1)[1]: t for k, t in weights.items() if k.split(".", 1)[0] == f"m{j}"})
        encoder.eval()
        members.append(encoder)
    return members, [tuple(c) for c in meta["checks"]], meta["seconds"]


def save_encoders(stem: str, members: list[CompactVisionEncoder], checks: list, seconds: float) -> None:
    os.makedirs(os.path.dirname(stem), exist_ok=True)
    save_file({f"m{j}.{k}": t.contiguous() for j, m in enumerate(members) for k, t in m.state_dict().items()},
              stem + ".safetensors")
    with open(stem + ".json.tmp", "w") as f:
        json.dump({"members": len(members), "checks": checks, "seconds": seconds}, f)
    os.replace(stem + ".json.tmp", stem + ".json")


PROBE_GROUPS = 3
"""``decay="inner"``: the probe's training tasks are held out in this many groups (sorted, task ``i`` in group
``i % 3``) to choose its weight decay."""


def probe_features(feats: dict[str, torch.Tensor], entries: dict[str, list[dict]], probe_tasks: set[str],
                   probe_pairs: int, seed: int, decay: float | str = PROBE_DECAY) -> dict:
    """The linear Bradley-Terry probe on frozen pair features (``feats[split]``, the pairs of ``entries[split]``):
    fitted on the training pairs of ``probe_tasks`` (``probe_pairs`` > 0: that many of their non-tie pairs, drawn
    by ``seed``), scored on every other split and on each held-out task of ``test`` alone. ``decay``: its weight
    decay, or ``"inner"``: chosen by :func:`~rlaif.critic.diagnostics.select_probe_decay` on :data:`PROBE_GROUPS`
    groups of the probe's own training tasks (the held-out tasks never seen), recorded as ``decay`` and
    ``decay_scores``."""
    evals = {s: (feats[s], entries[s]) for s in entries if s != "train"}
    for task in sorted({e["task"] for e in entries["test"]}):  # each held-out task on its own
        ids = [i for i, e in enumerate(entries["test"]) if e["task"] == task]
        evals[f"test:{task}"] = (feats["test"][ids], [entries["test"][i] for i in ids])
    probe_ids = [i for i, e in enumerate(entries["train"]) if e["task"] in probe_tasks]
    if probe_pairs:  # that many of the non-tie pairs (the ones the probe fits)
        probe_ids = [i for i in probe_ids if entries["train"][i]["verdict"] != 0]
        keep = torch.randperm(len(probe_ids), generator=torch.Generator().manual_seed(seed))
        probe_ids = sorted(probe_ids[i] for i in keep[:probe_pairs].tolist())
    x, fit = feats["train"][probe_ids], [entries["train"][i] for i in probe_ids]
    chosen = {}
    if decay == "inner":
        order = sorted({e["task"] for e in fit})
        chosen = select_probe_decay(x, fit, [order.index(e["task"]) % PROBE_GROUPS for e in fit], seed=seed)
        decay = chosen["decay"]
    out = feature_probe(x, fit, evals, weight_decay=float(decay))
    return {**out, "decay": float(decay), **({"decay_scores": chosen["scores"]} if chosen else {})}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True, help="a validation dataset (its test split: held-out training tasks)")
    parser.add_argument("--variants", default="preset,steps6000", help=f"comma-separated, of {sorted(VARIANTS)}")
    parser.add_argument("--holdout", type=float, default=HOLDOUT, help="share of training episodes held out")
    parser.add_argument("--extra-stores", default="", help="comma-separated trajectory stores of other tasks, "
                        "for the variants with extra=True (the finetune flag --vision-extra-stores)")
    parser.add_argument("--appearance-store", default="", help="the training episodes recorded with render-time "
                        "domain randomisation (`rlaif collect --appearance S`, the dataset store's tasks, episodes, "
                        "qualities and seed), for the variants with appearance=True")
    parser.add_argument("--segment-store", default="", help="the training episodes recorded with their layout "
                        "(`rlaif collect --segmentation G`, the dataset store's tasks, episodes, qualities and seed; "
                        "default: the dataset's own store when it has them), for the variants with segments")
    parser.add_argument("--encoder-tasks", default="", help="comma-separated training tasks whose episodes the "
                        "encoder is pretrained on (default: all of the dataset's): with --probe-tasks, which of "
                        "the two needs more training tasks")
    parser.add_argument("--probe-tasks", default="", help="comma-separated training tasks whose pairs the linear "
                        "probe is fitted on (default: all of the dataset's)")
    parser.add_argument("--probe-decay", type=probe_decay_arg, default=PROBE_DECAY,
                        help="the linear probe's weight decay, or 'inner': chosen on "
                             f"{PROBE_GROUPS} held-out groups of its own training tasks (select_probe_decay)")
    parser.add_argument("--probe-pairs", type=int, default=0, help="fit the probe on this many of those non-tie "
                        "pairs (drawn by --seed; 0: all): the task count at a fixed pair count")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="vision_transfer", help="results/<name>.json")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--work", default="runs/bench_vision", help="per-variant records (WORK/NAME.jsonl): a "
                        "rerun after a kill skips the variants already measured")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown or names[0] != "preset":
        parser.error(f"variants must start with the baseline 'preset' and be among {sorted(VARIANTS)}; got {names}")
    if any(VARIANTS[n].get("diff") and VARIANTS[n].get("extra") for n in names):
        parser.error("a diff variant's reference frames are the dataset's own episodes': it takes no extra stores")
    meta, splits, data, store = load_validation(args.dataset, parser)
    torch.manual_seed(args.seed)
    train_ids = episodes_of(data["train"])
    subsets = {}
    for flag, value in (("--encoder-tasks", args.encoder_tasks), ("--probe-tasks", args.probe_tasks)):
        chosen = [t for t in value.split(",") if t]
        wrong = sorted(set(chosen) - set(meta["train_tasks"]))
        if wrong:
            parser.error(f"{flag}: {wrong} are not training tasks of {args.dataset} ({meta['train_tasks']})")
        subsets[flag] = set(chosen or meta["train_tasks"])
    n_probe = sum(e["task"] in subsets["--probe-tasks"] and e["verdict"] != 0 for e in data["train"].entries)
    if args.probe_pairs > n_probe:
        parser.error(f"--probe-pairs {args.probe_pairs}: the probe's training tasks have {n_probe} non-tie pairs")
    train_ids = [e for e in train_ids if store.meta(e).task in subsets["--encoder-tasks"]]
    frames, targets, owner = vision_targets((store.load(e) for e in train_ids), with_episode=True)
    held = heldout_mask(len(train_ids), args.holdout, args.seed)
    fit = ~held[owner]
    train_tasks = [store.meta(e).task for e in train_ids]
    task_index: dict[str, int] = {}
    for t in train_tasks:
        task_index.setdefault(t, len(task_index))
    groups = torch.tensor([task_index[train_tasks[o]] for o in owner.tolist()])  # each frame's task
    extra = [r for r in args.extra_stores.split(",") if r]
    if any(VARIANTS[n].get("extra") for n in names):
        if not extra:
            parser.error("the variants with extra=True need --extra-stores")
        refuse = set(TEST_TASKS) | set(meta.get("test_tasks", []))
        fitted_ids = [e for e, h in zip(train_ids, held.tolist()) if not h]
        extra_episodes, extra_tasks = extra_vision_episodes(extra, store.settings, refuse,
                                                            own_tasks={m.task for m in store.metas()},
                                                            fitted=fitted_ids)
        extra_frames, extra_targets, extra_owner = vision_targets(extra_episodes, with_episode=True)
        for t in extra_tasks:
            task_index.setdefault(t, len(task_index))
        print(json.dumps({"extra_frames": len(extra_frames)}), flush=True)
    dr_frames = dr_pairs = None
    if any(VARIANTS[n].get("appearance") for n in names):
        if not args.appearance_store:
            parser.error("the variants with appearance=True need --appearance-store")
        dr_store = same_episodes_store("--appearance-store", args.appearance_store, store, train_ids, parser,
                                       "appearance")
        dr_frames = vision_targets((dr_store.load(e) for e in train_ids), with_episode=True)[0]
        dr_pairs = pairs_from_store(data["train"], dr_store)
    seg_targets = None
    if any(VARIANTS[n].get("segments") for n in names):
        seg_path = args.segment_store or (store.root if store.settings.get("segmentation") else "")
        if not seg_path:
            parser.error("the variants with segments need --segment-store (a store recorded with `rlaif collect "
                         "--segmentation G`), or a dataset built on one")
        seg_store = same_episodes_store("--segment-store", str(seg_path), store, train_ids, parser, "segmentation")
        seg_targets = segment_targets(seg_store, train_ids)
    test_frames, test_targets, test_owner = vision_targets((store.load(e) for e in episodes_of(data["test"])),
                                                           with_episode=True)
    pairs = {s: torch.stack([d[i]["frames"] for i in tqdm(range(len(d)), desc=f"frames {s}", disable=True)])
             for s, d in data.items()}
    matrix, hands = None, {s: None for s in pairs}
    crops = [VARIANTS[n]["crop"] for n in names if VARIANTS[n].get("crop")]
    if crops:  # the gripper's pixel in every stored frame: the camera's matrix at the store's frame size
        from rlaif.envs import MetaWorldEnv

        native = min(frames.shape[-2:])
        if max(crops) > native:
            parser.error(f"a crop of {max(crops)} px needs frames at least that large; the store's are {native} px")
        env = MetaWorldEnv("reach", from_pixels=False, seed=0)
        matrix = env.camera_matrix(store.settings["camera"], tuple(frames.shape[-2:]))
        env.close()
        hands = {s: hand_of_pairs(d, store) for s, d in data.items()}
    rows, records = [], []
    work = os.path.join(args.work, f"{args.name}.jsonl")
    os.makedirs(args.work, exist_ok=True)
    key = {**pretraining_key(args.dataset, extra, subsets["--encoder-tasks"], args.seed, args.holdout,
                             args.appearance_store if dr_frames is not None else "", args.segment_store),
           "probe_tasks": sorted(subsets["--probe-tasks"]),
           **({"probe_pairs": args.probe_pairs} if args.probe_pairs else {}),
           **({"probe_decay": args.probe_decay} if args.probe_decay != PROBE_DECAY else {})}
    done = {}
    if os.path.exists(work):
        for line in open(work):
            try:
                r = json.loads(line)
            except ValueError:  # a line cut by a kill
                continue
            if r.get("key") == key:
                done[r["variant"]] = r
    for name in names:
        v = VARIANTS[name]
        if name in done and all(done[name].get(k) == x for k, x in v.items()):
            records.append(done[name])
            continue
        size = v.get("size", DEFAULT_SIZE)
        own_frames, own_pairs = (dr_frames, {**pairs, "train": dr_pairs}) if v.get("appearance") else (frames, pairs)
        sized = {s: views(f, hands[s], v, size, matrix, reference=f[:, :, :1]) for s, f in own_pairs.items()}
        weights = weights_for(v.get("weighting", "rule"), targets.shape[1])
        if v.get("segments"):  # the layout columns after the frame's own targets
            n_seg = seg_targets.shape[1]
            weights = torch.cat([weights, torch.full((n_seg,), v["segments"] * SEGMENT_WEIGHT / n_seg)])
        stem = encoder_cache(args.work, key, v)
        cached = load_encoders(stem, v)
        start = time.perf_counter()
        members, checks = [], []
        if v["steps"] and cached is None:  # the pretraining frames (every view of each, with its targets), sized once
            y = agnostic_targets(targets, owner) if v.get("agnostic") else targets
            if v.get("segments"):
                y = torch.cat([y, seg_targets], 1)
            x, y, grp = own_frames[fit], y[fit], groups[fit]
            ref = own_frames[first_frames(owner)[fit]] if v.get("diff") else None  # each episode's first stored frame
            if v.get("extra"):
                extra_groups = torch.tensor([task_index[extra_tasks[o]] for o in extra_owner.tolist()])
                more = agnostic_targets(extra_targets, extra_owner) if v.get("agnostic") else extra_targets
                x, y = torch.cat([x, extra_frames]), torch.cat([y, more])
                grp = torch.cat([grp, extra_groups])
            seen = views(x, y[:, HAND].double(), v, size, matrix, reference=ref)
            x, y, grp = torch.cat(seen), y.repeat(len(seen), 1), grp.repeat(len(seen))
        bt = None
        if v.get("pairs") and cached is None:  # training pairs of fitted episodes only: no held-out episode in it
            bt_frames, bt_verdicts = fitted_pairs(data["train"], (e for e, h in zip(train_ids, held.tolist()) if not h))
            bt = (resize(bt_frames, size), bt_verdicts)
        for j in range(v.get("members", 1) if cached is None else 0):
            encoder = CompactVisionEncoder(channels=v.get("channels", 32), dim=128)
            if v["steps"]:
                _, head = pretrain_vision(encoder, x, y, steps=v["steps"], seed=args.seed + 1000 * j, weights=weights,
                                          colour=v.get("colour", 0.0), groups=grp,
                                          centre_groups=v.get("centre", False), adversary=v.get("adversary", 0.0),
                                          ema=v.get("ema", 0.0), pairs=bt, pair_weight=v.get("pairs", 1.0),
                                          progress=False)
                own = agnostic_targets(targets, owner) if v.get("agnostic") else targets
                test_own = agnostic_targets(test_targets, test_owner) if v.get("agnostic") else test_targets
                checks.append((evaluate_vision(encoder, head, resize(frames[~fit], size), own[~fit]),
                               evaluate_vision(encoder, head, resize(test_frames, size), test_own)))
            else:  # an untrained encoder: only the probe (a frozen random CNN's features) is meaningful
                encoder.eval()
                nan = {"success_balanced_accuracy": float("nan"), "progress_r2": float("nan")}
                checks.append((nan, nan))
            members.append(encoder)
        if cached is None:
            seconds = time.perf_counter() - start
            if v["steps"]:
                save_encoders(stem, members, checks, seconds)
        else:  # pretrained by an earlier run that differs only in the probe's settings
            members, checks, seconds = cached
        mean = lambda rs: {k: sum(r[k] for r in rs) / len(rs) for k in rs[0]}  # noqa: E731
        heldout, transfer = mean([c[0] for c in checks]), mean([c[1] for c in checks])
        feats = {s: torch.cat([pair_features(m, view, grid=v.get("grid", 1)) for view in f for m in members], -1)
                 for s, f in sized.items()}
        del sized
        kept = features_file(stem, v)
        if v["steps"] and not os.path.exists(kept):  # for probe_features: the probe-only controls
            save_file({s: f.contiguous() for s, f in feats.items()}, kept + ".tmp")
            os.replace(kept + ".tmp", kept)
        probe = probe_features(feats, {s: d.entries for s, d in data.items()}, subsets["--probe-tasks"],
                               args.probe_pairs, args.seed, args.probe_decay)
        record = {"variant": name, **v, "size": size, "pretrain_seconds": seconds, "heldout_episodes": heldout,
                  "heldout_tasks": transfer, "probe": probe, "key": key, "encoder_cached": cached is not None}
        records.append(record)
        with open(work, "a") as f:
            f.write(json.dumps(record) + "\n")
        print(json.dumps({k: record[k] for k in ("variant", "pretrain_seconds")}), flush=True)
    base = records[0]
    for r in records:
        r["ratio_probe_heldout_tasks"] = r["probe"]["test"]["accuracy"] / base["probe"]["test"]["accuracy"]
        r["ratio_success_heldout_tasks"] = (r["heldout_tasks"]["success_balanced_accuracy"]
                                            / base["heldout_tasks"]["success_balanced_accuracy"])
        rows.append([r["variant"], r["pretrain_seconds"] / 60, r["heldout_episodes"]["success_balanced_accuracy"],
                     r["heldout_tasks"]["success_balanced_accuracy"], r["heldout_episodes"]["progress_r2"],
                     r["heldout_tasks"]["progress_r2"], r["probe"]["train"]["accuracy"],
                     r["probe"]["test"]["accuracy"], r["ratio_probe_heldout_tasks"]])
    print_table(["variant", "min", "success bal. (held-out ep.)", "success bal. (held-out tasks)",
                 "progress R2 (ep.)", "progress R2 (tasks)", "probe train", "probe held-out tasks",
                 "probe ratio vs preset"], rows)
    write_json(args.name, {"dataset": args.dataset, "store": data["train"].manifest["store"]["settings"],
                           "encoder_tasks": key["encoder_tasks"], "probe_tasks": key["probe_tasks"],
                           "probe_pairs": args.probe_pairs or None,
                           "seed": args.seed, "train_tasks": meta.get("train_tasks"),
                           "heldout_tasks": meta.get("test_tasks"), "baseline": "preset", "variants": records})


if __name__ == "__main__":
    main()
