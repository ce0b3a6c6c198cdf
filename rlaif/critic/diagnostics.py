"""Where a critic's judgement fails, measured stage by stage (frames -> vision -> binding -> verdict).

Each function returns a JSON-ready dict; :func:`run_diagnostics` gathers them
into ``diagnostics.json`` beside Table 1 (``rlaif evaluate-critic``), and the
report shows one line per diagnostic. Read them in order; the first ceiling
that is low is the stage that holds the critic back:

* :func:`frame_oracle_scores`: the ground-truth rule recomputed from the god's-eye
  facts of the *shown frames only* (:func:`rlaif.data.outcome.frame_oracle`):
  the ceiling the frames allow.
* :func:`instant_oracle_scores`: the same rule on the *states at the shown
  instants* only: a success that happened between two shown frames is not
  credited, since no picture shows it. The ceiling of a reader that sees each
  shown state exactly.
* :func:`decided_by_scores`: the share of pairs that success, speed (time of
  first success) and progress decide, and the accuracy of the oracles and the
  critic on each: which kind of pair the critic loses.
* :func:`generation_scores`: why free generation (the analysis, then the
  verdict) reads what it reads: how often it says "comparable" on a decided
  pair, its accuracy where it commits, its position bias, how often each
  trajectory's claim in its own analysis is true, and whether its verdict
  follows from its own claims (a verdict copied from a wrong analysis) or not.
* :func:`vision_scores`: the frozen vision encoder's pretraining head on frames
  of held-out episodes of the training tasks and of the test tasks, per target
  (compact backbones only).
* :func:`feature_probe`: a linear Bradley–Terry probe from the frozen pooled
  features of the two trajectories to the verdict, fitted on the training
  split: the ceiling that vision allows a linear reader; :func:`select_probe_decay`
  chooses its weight decay on held-out groups of the training pairs.
* :func:`frame_reader_probe`: a linear classifier from *one frame's* features to
  its transcript word, turned into the verdict by the rule: what reading each
  frame on its own gives (the analysis text names each frame's state), against
  the probe's comparison of the two trajectories.
* :func:`binding_scores`: the teacher-forced loss of the answer with the true
  video, with the two trajectories swapped, and with another sample's video.
  Swapped > true means the critic knows which frames are trajectory 1's; other
  > true means it reads the video at all.
* :func:`verdict_source`: the forced binary verdict right after the prompt,
  after the ground-truth analysis, and (from Table 1's records) after the
  critic's own analysis. High after the ground-truth analysis and low after its
  own means the analysis, i.e. the reading of the video, is the weak part.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from rlaif.critic.compact import VISION_TARGETS
from rlaif.critic.data import encode_split
from rlaif.critic.evaluate import binary_prefix, both_orders_verdict, pick_pairs, wilson_interval
from rlaif.critic.model import CriticGPT
from rlaif.data.dataset import InstructionDataset
from rlaif.data.outcome import ShownFrames, frame_oracle, preference_to_verdict, shown_frames
from rlaif.data.templates import claims_verdict, parse_claims

__all__ = ["accuracy_record", "verdict_record", "frame_oracle_scores", "instant_verdicts", "instant_oracle_scores",
           "DECIDERS", "decided_by_scores", "generation_scores", "vision_scores", "feature_probe",
           "select_probe_decay", "STATE_SETS", "STATE_COLUMNS", "AGNOSTIC_STATES",
           "state_pair_features", "frame_score_probe", "state_probe_scores", "frame_reader_probe",
           "binding_scores",
           "verdict_source", "run_diagnostics", "diagnostics_lines"]


def accuracy_record(correct: int, n: int, **extra) -> dict:
    """``{"accuracy", "ci95", "pairs", "correct", ...}`` for ``correct`` of ``n``."""
    lo, hi = wilson_interval(correct, n)
    return {"accuracy": correct / n if n else float("nan"), "ci95": [lo, hi], "pairs": n, "correct": correct, **extra}


def _non_tie(entries: Sequence[dict]) -> list[int]:
    return [i for i, e in enumerate(entries) if e["verdict"] != 0]


def pair_kind(entry: dict) -> str:
    """The sources of a pair's two trajectories, sorted and joined (``graded``, ``graded+snapshots``,
    ``snapshots``, ...; ``graded`` for entries written before datasets recorded their sources)."""
    kinds = sorted(set(entry.get("sources", ("graded", "graded"))))
    return "+".join(kinds)


def verdict_record(said: torch.Tensor, entries: Sequence[dict], ids: Sequence[int]) -> dict:
    """:func:`accuracy_record` of verdicts ``said`` for ``entries[ids]``, with ``per_task`` when they span tasks
    and ``per_kind`` (:func:`pair_kind`) when they mix trajectory sources."""
    truth = torch.tensor([entries[i]["verdict"] for i in ids])
    right = (said == truth).tolist()
    out = accuracy_record(sum(right), len(ids))
    for key, labels in (("per_task", [entries[i].get("task") for i in ids]),  # which task the ceiling is lost on
                        ("per_kind", [pair_kind(entries[i]) for i in ids])):  # expert pairs, agent pairs, mixed
        if len(set(labels)) > 1:
            out[key] = {t: accuracy_record(sum(r for r, u in zip(right, labels) if u == t), labels.count(t))
                        for t in sorted(set(labels))}
    return out


# ------------------------------------------------------------ frame oracle
def frame_oracle_scores(dataset: InstructionDataset) -> dict:
    """Accuracy of the rule on the shown frames' facts against the full-rate ground truth, on non-tie pairs.

    A frame-oracle tie on a decided pair counts as wrong (reported as ``said_tie``).
    """
    idx = _non_tie(dataset.entries)
    if idx and "shown" not in dataset.entries[idx[0]]:
        raise ValueError(f"{dataset.root}: entries have no 'shown' frame facts (a schema-1 dataset); rebuild it")
    verdicts = [preference_to_verdict(frame_oracle(*(ShownFrames.from_dict(s) for s in dataset.entries[i]["shown"])))
                for i in idx]
    truth = [dataset.entries[i]["verdict"] for i in idx]
    return accuracy_record(sum(v == t for v, t in zip(verdicts, truth)), len(idx),
                           said_tie=sum(v == 0 for v in verdicts))


def _episode_steps(store, cache: dict, episode_id: str):
    if episode_id not in cache:
        cache[episode_id] = store.load(episode_id)["steps"].select(("next", "success"), ("next", "env_reward"))\
            .to_tensordict()
    return cache[episode_id]


def instant_verdicts(dataset: InstructionDataset, store, ids: Sequence[int] | None = None) -> dict[int, int]:
    """The rule recomputed from the *states at the shown instants* (:func:`shown_frames` with ``instant``):
    success only where the shown state itself succeeds. ``{entry index: verdict}`` for ``ids`` (default:
    the non-tie entries)."""
    ids = _non_tie(dataset.entries) if ids is None else ids
    cache: dict = {}
    out = {}
    for i in ids:
        e = dataset.entries[i]
        shown = [shown_frames(_episode_steps(store, cache, eid), start, [start + t for t in s["steps"]], instant=True)
                 for eid, start, s in zip(e["episodes"], e["starts"], e["shown"])]
        out[i] = preference_to_verdict(frame_oracle(*shown))
    return out


def instant_oracle_scores(dataset: InstructionDataset, store) -> dict:
    """Accuracy of the rule on the shown *instants'* states (:func:`instant_verdicts`) against the full-rate
    ground truth, on non-tie pairs, per task: the ceiling of a reader that sees each shown state exactly (the
    frame oracle also credits a success between two shown frames, which no picture shows)."""
    return _instant_record(dataset, instant_verdicts(dataset, store))


def _instant_record(dataset: InstructionDataset, said: dict[int, int]) -> dict:
    ids = list(said)
    return {**verdict_record(torch.tensor([said[i] for i in ids], dtype=torch.long), dataset.entries, ids),
            "said_tie": sum(v == 0 for v in said.values())}


DECIDERS = ("success", "speed", "progress")
"""What decides a non-tie pair (:attr:`rlaif.data.outcome.Comparison.reason`)."""


def _record_verdicts(records: Sequence[dict]) -> dict[str, dict[int, int]]:
    """The critic's verdicts per reading, ``{reading: {entry index: verdict}}``: its free generation, and the
    binary verdict read in both orders after the binary judgement prompt (``direct``) and after its own
    analysis (``binary``), where the records hold them."""
    out: dict[str, dict[int, int]] = {"free": {r["index"]: r["verdict"] for r in records}}
    for reading, key in (("direct", "direct_logp"), ("binary", "binary_logp")):
        both = [r for r in records if key in r and key in (r.get("swapped") or {})]
        if both:
            out[reading] = {r["index"]: both_orders_verdict(r, key) for r in both}
    return out


def decided_by_scores(dataset: InstructionDataset, *, records: Sequence[dict] | None = None,
                      instant: dict[int, int] | None = None) -> dict:
    """Per deciding reason (:data:`DECIDERS`): its share of the split's non-tie pairs, and on those pairs the
    accuracy of the frame oracle, the instant oracle (``instant``, :func:`instant_verdicts`) and each of the
    critic's readings in ``records`` (Table 1's, :func:`_record_verdicts`; on the pairs judged)."""
    ids = _non_tie(dataset.entries)
    entries = dataset.entries
    readings = {"frame_oracle": {i: entries[i]["frame_oracle"] for i in ids if "frame_oracle" in entries[i]}}
    if instant:
        readings["instant_oracle"] = instant
    if records:
        readings.update({f"critic_{k}": v for k, v in _record_verdicts(records).items()})
    out = {}
    for reason in DECIDERS:
        mine = [i for i in ids if entries[i]["reason"] == reason]
        row = {"pairs": len(mine), "share": len(mine) / len(ids) if ids else float("nan")}
        for name, said in readings.items():
            judged = [i for i in mine if i in said]
            if judged:
                row[name] = accuracy_record(sum(said[i] == entries[i]["verdict"] for i in judged), len(judged))
        out[reason] = row
    return out


def generation_scores(dataset: InstructionDataset, records: Sequence[dict]) -> dict:
    """Why free generation reads what it reads, from Table 1's ``records`` (decided pairs) and the dataset's
    ground-truth analyses (``grounded`` style: :func:`~rlaif.data.templates.parse_claims`):

    * ``said_tie`` / ``abstained``: shares of the pairs answered "comparable" / not parsed; ``committed``:
      accuracy where it named a trajectory;
    * ``says_1`` against ``truth_1``: the share of committed verdicts and of true verdicts naming trajectory 1
      (a position bias);
    * ``claims_true``: the share of its own claims on success that are true (per trajectory, against the
      true analysis), and ``both_claims_true`` the share of pairs where both are;
    * ``follows_claims``: the share of verdicts that its own claims imply (:func:`claims_verdict`), with the
      accuracy where the two success claims are true / where one is not;
    * ``tie_from_claims``: of its "comparable" answers, the share its own claims imply;
    * ``binary_agrees``: the share of committed verdicts equal to its binary verdict after the same analysis.
    """
    entries = dataset.entries
    recs = [r for r in records if entries[r["index"]]["verdict"] != 0]
    n = len(recs)
    if not n:
        return {"pairs": 0}
    said = [r["verdict"] for r in recs]
    truth = [r["truth"] for r in recs]
    own = [parse_claims(r.get("reply")) for r in recs]
    true = [parse_claims(entries[r["index"]].get("analysis")) for r in recs]
    committed = [i for i in range(n) if said[i] in (1, 2)]
    ties = [i for i in range(n) if said[i] == 0]

    def acc(ids: Sequence[int]) -> dict:
        return accuracy_record(sum(said[i] == truth[i] for i in ids), len(ids))

    out = {"pairs": n, "said_tie": len(ties) / n, "abstained": sum(v is None for v in said) / n,
           "accuracy": acc(range(n)), "committed": acc(committed),
           "says_1": sum(said[i] == 1 for i in committed) / len(committed) if committed else float("nan"),
           "truth_1": sum(t == 1 for t in truth) / n}
    if any(true):  # a ``simulator``-style dataset's analyses have no grounded claims to read
        claim_pairs = [(o[k], t[k]) for o, t in zip(own, true) for k in (1, 2) if k in o and k in t]
        both_true = [i for i in range(n) if all(k in own[i] and k in true[i]
                                                and own[i][k].success == true[i][k].success for k in (1, 2))]
        right_claims = set(both_true)
        implied = [claims_verdict(o) for o in own]
        out.update({
            "claims_true": (sum(o.success == t.success for o, t in claim_pairs) / len(claim_pairs)
                            if claim_pairs else float("nan")),
            "claims_parsed": sum(len(o) for o in own) / (2 * n),
            "both_claims_true": len(both_true) / n,
            "follows_claims": sum(implied[i] is not None and implied[i] == said[i] for i in range(n)) / n,
            "accuracy_claims_true": acc(both_true),
            "accuracy_claims_wrong": acc([i for i in range(n) if i not in right_claims]),
            "tie_from_claims": sum(implied[i] == 0 for i in ties) / len(ties) if ties else float("nan")})
    binary = [i for i in committed if "binary_verdict" in recs[i]]
    if binary:
        out["binary_agrees"] = sum(recs[i]["binary_verdict"] == said[i] for i in binary) / len(binary)
    return out


# ------------------------------------------------------------------ vision
def vision_scores(backbone_dir, groups: dict[str, Sequence[str]], store) -> dict:
    """The vision pretraining head's held-out quality per target on each group of episodes (compact backbones)."""
    from rlaif.critic.compact import evaluate_vision, load_vision_head, vision_targets

    encoder, head = load_vision_head(backbone_dir)
    out = {}
    for name, ids in groups.items():
        if not ids:
            continue
        frames, targets = vision_targets(store.load(e) for e in ids)
        out[name] = {"episodes": len(ids), **evaluate_vision(encoder, head, frames, targets)}
    return out


# ------------------------------------------------------------ feature probe
def _pair_features(features: torch.Tensor) -> torch.Tensor:
    """``(N, 2, K, P, C)`` -> ``(N, K * C)``: trajectory 2's per-frame pooled features minus trajectory 1's."""
    f = features.float().mean(3)
    return (f[:, 1] - f[:, 0]).flatten(1)


def feature_probe(train_features: torch.Tensor, train_entries: Sequence[dict],
                  evals: dict[str, tuple[torch.Tensor, Sequence[dict]]], *, steps: int = 300,
                  weight_decay: float = 1e-3, seed: int = 0) -> dict:
    """A linear Bradley–Terry probe ``P(2 better) = sigmoid(w . (f2 - f1))`` fitted on the training split's
    non-tie pairs (antisymmetric, so the order of the two trajectories cannot bias it), scored per split."""
    idx = _non_tie(train_entries)
    x = _pair_features(train_features[idx])
    y = torch.tensor([float(train_entries[i]["verdict"] == 2) for i in idx])
    std = x.std(0).clamp(min=1e-4)
    xs = x / std  # no centring: keeps the probe antisymmetric in the two trajectories
    g = torch.Generator().manual_seed(seed)
    w = torch.zeros(x.shape[1], requires_grad=True)
    opt = torch.optim.Adam([w], lr=1e-2)
    for _ in range(steps):
        batch = torch.randint(len(xs), (min(256, len(xs)),), generator=g)
        loss = F.binary_cross_entropy_with_logits(xs[batch] @ w, y[batch]) + weight_decay * (w * w).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return _probe_record(train_features, train_entries, evals,
                         lambda f: torch.where((_pair_features(f) / std) @ w > 0, 2, 1))


def _probe_record(train_features: torch.Tensor, train_entries: Sequence[dict],
                  evals: dict[str, tuple[torch.Tensor, Sequence[dict]]], say) -> dict:
    """A fitted probe's :func:`verdict_record` on the non-tie pairs of the training split and of each of
    ``evals`` (``say``: features of those pairs -> verdicts 1 / 2)."""
    out = {}
    for name, (feats, entries) in {"train": (train_features, train_entries), **evals}.items():
        ids = _non_tie(entries)
        if ids:
            with torch.no_grad():
                out[name] = verdict_record(say(feats[ids]), entries, ids)
    return out


PROBE_DECAYS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
"""The weight decays :func:`select_probe_decay` chooses among: from next to none to so strong that the probe's
weights approach the direction of the two verdicts' mean feature difference (the probe's default is 1e-3)."""


def select_probe_decay(train_features: torch.Tensor, train_entries: Sequence[dict], groups: Sequence[int], *,
                       decays: Sequence[float] = PROBE_DECAYS, steps: int = 300, seed: int = 0) -> dict:
    """The :func:`feature_probe` weight decay chosen without the held-out data: each group of training pairs
    (``groups[i]``: e.g. a group of tasks) held out in turn, the probe fitted on the others with every decay and
    scored on it; the decay with the best mean held-out accuracy wins (the smaller on a tie). A probe of a fixed
    decay over features of different widths compares their widths' overfitting as much as their content; chosen
    this way, each feature set gets the regularisation it needs. Returns ``{"decay", "scores": {decay: mean}}``."""
    if len(groups) != len(train_entries):
        raise ValueError(f"groups: one per training pair ({len(train_entries)}), got {len(groups)}")
    names = sorted(set(groups))
    if len(names) < 2:
        raise ValueError("select_probe_decay needs at least 2 groups to hold out in turn")
    scores = {}
    for decay in decays:
        accs = []
        for held in names:
            fit = [i for i, g in enumerate(groups) if g != held]
            out = [i for i, g in enumerate(groups) if g == held]
            rec = feature_probe(train_features[fit], [train_entries[i] for i in fit],
                                {"held": (train_features[out], [train_entries[i] for i in out])},
                                steps=steps, weight_decay=decay, seed=seed)
            if "held" in rec:
                accs.append(rec["held"]["accuracy"])
        scores[decay] = sum(accs) / len(accs) if accs else float("nan")
    best = max(decays, key=lambda d: (scores[d], -d))
    return {"decay": best, "scores": {str(d): a for d, a in scores.items()}}


AGNOSTIC_STATES = ("hand_obj_distance", "obj_dx", "obj_dy", "obj_dz", "obj_moved")
"""Task-agnostic columns derived from the positions: the hand-object distance, the object's displacement from its
episode's first state (xyz) and that displacement's length."""
STATE_COLUMNS = VISION_TARGETS + AGNOSTIC_STATES
STATE_SETS = {"positions": VISION_TARGETS[8:], "agnostic": VISION_TARGETS[8:] + AGNOSTIC_STATES,
              "all": VISION_TARGETS}
"""The state columns :func:`state_probe_scores` reads (of :data:`STATE_COLUMNS`): ``positions``, the hand,
gripper and object, the same robot and geometry in every task; ``agnostic``, with :data:`AGNOSTIC_STATES`
beside them; ``all``, :data:`~rlaif.critic.compact.VISION_TARGETS`: the positions with the task's own success,
progress and info signals."""


def _instant_states(store, cache: dict, episode_id: str) -> torch.Tensor:
    """``(T + 1, 20)`` the state after each step of an episode (row 0: the reset's, with no success or reward), in
    :data:`STATE_COLUMNS`' order (the vision targets as :func:`~rlaif.critic.compact.vision_targets` computes them
    for a stored frame, at the instant instead of over the steps since the previous frame, then
    :data:`AGNOSTIC_STATES`)."""
    from rlaif.envs import INFO_KEYS

    if episode_id not in cache:
        steps = store.load(episode_id)["steps"]
        nxt = steps["next"]
        info = [nxt["info", k].float().reshape(-1, 1) for k in INFO_KEYS]
        info = [x.clamp(max=1.0) if k == "obj_to_target" else x for k, x in zip(INFO_KEYS, info)]
        after = torch.cat([nxt["success"].float().reshape(-1, 1), nxt["env_reward"].float().reshape(-1, 1) / 10.0,
                           *info, nxt["observation"][:, :7].float()], -1)
        reset = torch.cat([torch.zeros(2 + len(INFO_KEYS)), steps["observation"][0, :7].float()])[None]
        states = torch.cat([reset, after])
        hand, obj = states[:, 8:11], states[:, 12:15]
        moved = obj - obj[:1]
        cache[episode_id] = torch.cat([states, (hand - obj).norm(dim=-1, keepdim=True), moved,
                                       moved.norm(dim=-1, keepdim=True)], -1)
    return cache[episode_id]


def state_pair_features(dataset: InstructionDataset, store, columns: Sequence[str]) -> torch.Tensor:
    """``(N, 2, K, 1, D)``: the true states at each pair's shown instants (``columns`` of :data:`STATE_COLUMNS`),
    in :func:`feature_probe`'s layout."""
    order = STATE_COLUMNS
    unknown = [c for c in columns if c not in order]
    if unknown:
        raise ValueError(f"unknown state columns {unknown}; choose among {order}")
    pick = [order.index(c) for c in columns]
    cache: dict = {}
    out = []
    for e in dataset.entries:
        both = [_instant_states(store, cache, eid)[[start + t for t in s["steps"]]][:, pick]
                for eid, start, s in zip(e["episodes"], e["starts"], e["shown"])]
        out.append(torch.stack(both))
    return torch.stack(out)[:, :, :, None]


def frame_score_probe(train_features: torch.Tensor, train_entries: Sequence[dict],
                      evals: dict[str, tuple[torch.Tensor, Sequence[dict]]], *, hidden: int = 64, steps: int = 1500,
                      seed: int = 0) -> dict:
    """A nonlinear Bradley–Terry reader of ``(N, 2, K, 1, D)`` features: a trajectory's score is the sum over its
    frames of an MLP (2 x ``hidden``) of the frame's standardised features and its position among the K, and
    ``P(2 better) = sigmoid(score_2 - score_1)``; fitted on the training split's non-tie pairs, scored per split
    (as :func:`feature_probe`, which is its linear, position-blind special case)."""
    idx = _non_tie(train_entries)
    x = train_features[idx].float().mean(3)  # N, 2, K, D
    y = torch.tensor([float(train_entries[i]["verdict"] == 2) for i in idx])
    mu, sd = x.flatten(0, 2).mean(0), x.flatten(0, 2).std(0).clamp(min=1e-4)
    k, d = x.shape[2], x.shape[3]
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    mlp = torch.nn.Sequential(torch.nn.Linear(d + k, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                              torch.nn.ReLU(), torch.nn.Linear(hidden, 1))

    def score(f: torch.Tensor) -> torch.Tensor:  # N, 2, K, D -> N, 2
        where = torch.eye(k).expand(*f.shape[:3], k)
        return mlp(torch.cat([(f - mu) / sd, where], -1)).squeeze(-1).sum(-1)

    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3, weight_decay=1e-4)
    for _ in range(steps):
        batch = torch.randint(len(x), (min(256, len(x)),), generator=g)
        s = score(x[batch])
        loss = F.binary_cross_entropy_with_logits(s[:, 1] - s[:, 0], y[batch])
        opt.zero_grad()
        loss.backward()
        opt.step()
    def say(f: torch.Tensor) -> torch.Tensor:
        s = score(f.float().mean(3))
        return torch.where(s[:, 1] > s[:, 0], 2, 1)

    return _probe_record(train_features, train_entries, evals, say)


def state_probe_scores(train: InstructionDataset, test: InstructionDataset, store) -> dict:
    """Readers of the *true states* at the shown instants instead of an encoder's features, fitted on ``train``'s
    pairs and read on ``test``'s (per task), for each of :data:`STATE_SETS`: ``linear`` (:func:`feature_probe`)
    and ``mlp`` (:func:`frame_score_probe`). What a reader of the frames could transfer to unseen tasks if
    vision recovered these states exactly, beside the instant oracle, which applies each task's own rule to
    them. ``{set: {"linear": record, "mlp": record}}``."""
    every = {split: state_pair_features(ds, store, STATE_COLUMNS) for split, ds in (("train", train), ("test", test))}
    out = {}
    for name, columns in STATE_SETS.items():
        pick = [STATE_COLUMNS.index(c) for c in columns]
        feats = {split: f[..., pick] for split, f in every.items()}
        evals = {"test": (feats["test"], test.entries)}
        out[name] = {"linear": feature_probe(feats["train"], train.entries, evals),
                     "mlp": frame_score_probe(feats["train"], train.entries, evals)}
    return out


# ------------------------------------------------------------ frame reader
_LEVEL_VALUES = (0.125, 0.375, 0.625, 0.875)
"""A representative progress inside each of :data:`~rlaif.data.templates.PROGRESS_LEVELS` (any two levels differ
by more than the rule's progress margin, so a level difference decides, as it does for the analysis text)."""


def _frame_words(entries: Sequence[dict]) -> torch.Tensor:
    """``(N, 2, K)`` transcript word of each shown frame: 0..3 its progress level, 4 success."""
    from rlaif.data.templates import PROGRESS_LEVELS, progress_level

    levels = [w for _, w in PROGRESS_LEVELS]
    return torch.tensor([[[4 if ok else levels.index(progress_level(p)) for ok, p in zip(s["success"], s["progress"])]
                          for s in e["shown"]] for e in entries])


def _verdict_from_words(words: torch.Tensor, entry: dict) -> int:
    shown = [ShownFrames(tuple(entry["shown"][k]["steps"]), tuple(bool(w == 4) for w in words[k].tolist()),
                         tuple(_LEVEL_VALUES[min(int(w), 3)] for w in words[k].tolist())) for k in range(2)]
    return preference_to_verdict(frame_oracle(*shown))


def frame_reader_probe(train_features: torch.Tensor, train_entries: Sequence[dict],
                       evals: dict[str, tuple[torch.Tensor, Sequence[dict]]], *, steps: int = 600,
                       seed: int = 0) -> dict:
    """A per-frame reader: a linear classifier from one frame's frozen pooled features to its transcript word
    (success, else the progress level), fitted on every frame of the training split, whose words are turned
    into the verdict by the rule (:func:`frame_oracle` on the predicted facts). It bounds what reading each
    frame *on its own* gives, against :func:`feature_probe`, which compares the two trajectories; per split:
    the verdict's accuracy on non-tie pairs, the word accuracy and success's balanced accuracy per frame."""
    x = train_features.float().mean(3)  # (N, 2, K, C)
    y = _frame_words(train_entries).reshape(-1)
    x = x.reshape(-1, x.shape[-1])
    mean, std = x.mean(0), x.std(0).clamp(min=1e-4)
    g = torch.Generator().manual_seed(seed)
    head = torch.nn.Linear(x.shape[1], 5)
    with torch.no_grad():
        head.weight.normal_(0.0, 0.01, generator=g)
        head.bias.zero_()
    opt = torch.optim.Adam(head.parameters(), lr=1e-2, weight_decay=1e-4)
    for _ in range(steps):
        batch = torch.randint(len(x), (min(512, len(x)),), generator=g)
        loss = F.cross_entropy(head((x[batch] - mean) / std), y[batch])
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = {}
    for name, (feats, entries) in {"train": (train_features, train_entries), **evals}.items():
        with torch.no_grad():
            said = head((feats.float().mean(3) - mean) / std).argmax(-1)  # (N, 2, K)
        truth = _frame_words(entries)
        done_t, done_p = truth == 4, said == 4
        rates = [float((done_p[done_t == v] == v).float().mean()) for v in (True, False) if bool((done_t == v).any())]
        ids = _non_tie(entries)
        correct = sum(_verdict_from_words(said[i], entries[i]) == entries[i]["verdict"] for i in ids)
        out[name] = accuracy_record(correct, len(ids), word_accuracy=float((said == truth).float().mean()),
                                    success_balanced_accuracy=sum(rates) / len(rates))
    return out


# ------------------------------------------------------------------ binding
def _answer_losses(critic: CriticGPT, prompts, answers, features) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample, from one forward pass: the mean cross-entropy of the answer tokens, and that of the verdict
    digit alone (the last answer token before EOS)."""
    enc = critic.tokenize(prompts, answers)
    embeds, mask, labels = critic._embed(enc["input_ids"], enc["attention_mask"], features, enc["labels"])
    logits = critic.lm(inputs_embeds=embeds, attention_mask=mask).logits
    target = labels[:, 1:]
    ce = F.cross_entropy(logits[:, :-1].transpose(1, 2).float(), target, ignore_index=-100, reduction="none")
    labelled = target != -100
    count = labelled.sum(1)
    last = labelled.float().cumsum(1).eq((count - 1).clamp(min=1).unsqueeze(1)) & labelled  # second to last
    digit = last.float().argmax(1)
    return ce.sum(1) / count.clamp(min=1), ce.gather(1, digit.unsqueeze(1)).squeeze(1)


@torch.no_grad()
def binding_scores(critic: CriticGPT, dataset: InstructionDataset, features: torch.Tensor, *,
                   max_pairs: int = 128, batch_size: int = 16, seed: int = 0) -> dict:
    """Teacher-forced answer loss (per token, and of the verdict digit) with the true video, the two trajectories
    swapped, and another sample's video, on non-tie pairs drawn evenly across tasks."""
    idx = pick_pairs(dataset.entries, max_pairs, seed)
    sums = {f"{v}_{part}": 0.0 for v in ("true", "swapped", "other") for part in ("answer", "verdict")}
    for s in range(0, len(idx), batch_size):
        chunk = idx[s:s + batch_size]
        prompts = [dataset.entries[i]["conversations"][0]["value"] for i in chunk]
        answers = [dataset.entries[i]["conversations"][1]["value"] for i in chunk]
        feats = features[chunk]
        videos = {"true": feats, "swapped": feats.flip(1), "other": feats.roll(1, 0)}
        for name, f in videos.items():
            answer, verdict = _answer_losses(critic, prompts, answers, f)
            sums[f"{name}_answer"] += float(answer.sum())
            sums[f"{name}_verdict"] += float(verdict.sum())
    out = {k: v / max(1, len(idx)) for k, v in sums.items()}
    out["pairs"] = len(idx)
    out["swap_gap"] = out["swapped_answer"] - out["true_answer"]
    out["other_gap"] = out["other_answer"] - out["true_answer"]
    return out


# ----------------------------------------------------------- verdict source
@torch.no_grad()
def verdict_source(critic: CriticGPT, dataset: InstructionDataset, features: torch.Tensor, *,
                   records: Sequence[dict] | None = None, max_pairs: int = 128, batch_size: int = 16,
                   seed: int = 0) -> dict:
    """Binary-verdict accuracy right after the prompt and after the ground-truth analysis (teacher-forced);
    with ``records`` (Table 1's, same split), also after the critic's own analysis."""
    from rlaif.data.templates import ANSWER_PREFIX

    idx = pick_pairs(dataset.entries, max_pairs, seed)
    right = {"after_prompt": 0, "after_truth_analysis": 0}
    for s in range(0, len(idx), batch_size):
        chunk = idx[s:s + batch_size]
        prompts = [dataset.entries[i]["conversations"][0]["value"] for i in chunk]
        truth = torch.tensor([dataset.entries[i]["verdict"] for i in chunk])
        conts = {"after_prompt": [ANSWER_PREFIX] * len(chunk),
                 "after_truth_analysis": [binary_prefix(dataset.entries[i]["analysis"]) for i in chunk]}
        for name, cont in conts.items():
            lp = critic.choice_logits(prompts, cont, [" 1", " 2"], features=features[chunk])
            right[name] += int((torch.where(lp[:, 0] >= lp[:, 1], 1, 2) == truth).sum())
    out = {k: accuracy_record(v, len(idx)) for k, v in right.items()}
    if records:
        out["after_own_analysis"] = accuracy_record(sum(r["binary_verdict"] == r["truth"] for r in records),
                                                    len(records))
    return out


# ----------------------------------------------------------------- gather
def run_diagnostics(critic: CriticGPT, datasets: dict[str, InstructionDataset], *, backbone_dir=None,
                    records: dict[str, Sequence[dict]] | None = None, max_pairs: int = 128,
                    progress: bool = True) -> dict:
    """Every diagnostic for a critic on a dataset's splits (``datasets`` must hold ``"train"``)."""
    if "train" not in datasets:
        raise ValueError("the diagnostics need the training split (for the feature probe)")
    from rlaif.collect import TrajectoryStore

    out: dict = {"frame_oracle": {s: frame_oracle_scores(d) for s, d in datasets.items()}}
    store = TrajectoryStore(datasets["train"].manifest["store"]["root"])
    instant = {s: instant_verdicts(d, store) for s, d in datasets.items()}
    out["instant_oracle"] = {s: _instant_record(d, instant[s]) for s, d in datasets.items()}
    out["decided_by"] = {s: decided_by_scores(d, records=(records or {}).get(s), instant=instant[s])
                         for s, d in datasets.items()}
    if records:
        out["generation"] = {s: generation_scores(d, records[s]) for s, d in datasets.items() if records.get(s)}
    if backbone_dir is not None:
        episodes = {s: sorted({e for x in d.entries for e in x["episodes"]}) for s, d in datasets.items() if s != "train"}
        by_task: dict[str, set] = {}
        for x in datasets["test"].entries if "test" in datasets else []:
            by_task.setdefault(x["task"], set()).update(x["episodes"])
        groups = {**episodes, **{f"test/{t}": sorted(ids) for t, ids in sorted(by_task.items())}}
        out["vision"] = vision_scores(backbone_dir, groups, store)
        summary = Path(backbone_dir) / "backbone.json"
        if summary.exists() and json.loads(summary.read_text()).get("vision_heldout", {}).get("frames"):
            out["vision"] = {"train (held-out episodes)": json.loads(summary.read_text())["vision_heldout"],
                             **out["vision"]}
    features = {s: encode_split(critic, d, progress=progress, desc=f"features {s}") for s, d in datasets.items()}
    evals = {s: (features[s], d.entries) for s, d in datasets.items() if s != "train"}
    out["feature_probe"] = feature_probe(features["train"], datasets["train"].entries, evals)
    out["frame_reader"] = frame_reader_probe(features["train"], datasets["train"].entries, evals)
    out["binding"], out["verdict_source"] = {}, {}
    for s, d in tqdm(datasets.items(), desc="binding / verdict source", disable=not progress):
        out["binding"][s] = binding_scores(critic, d, features[s], max_pairs=max_pairs)
        out["verdict_source"][s] = verdict_source(critic, d, features[s], records=(records or {}).get(s),
                                                  max_pairs=max_pairs)
    return out


def diagnostics_lines(diag: dict, splits: Sequence[str] | None = None) -> list[str]:
    """One markdown line per diagnostic (the report's and the README's summary); ``splits`` default: all."""
    if splits is None:
        splits = list(diag.get("frame_oracle", {}))
    def acc(rec: dict | None) -> str:
        return "n/a" if not rec else f"{rec['accuracy']:.2f}"

    def per_split(table: dict) -> str:
        return " / ".join(f"{s} {acc(table.get(s))}" for s in splits if s in table)

    lines = [f"- **Frame oracle** (the rule on the shown frames' facts; the frames' ceiling): "
             f"{per_split(diag.get('frame_oracle', {}))}"]
    if diag.get("instant_oracle"):
        lines.append(f"- **Instant oracle** (the rule on the shown states only; a success between frames is not "
                     f"seen): {per_split(diag['instant_oracle'])}")
    decided = diag.get("decided_by", {})
    if decided:
        def reason_cell(row: dict) -> str:
            names = [k for k in ("critic_direct", "critic_free", "instant_oracle") if k in row]
            return (f"{row['share']:.2f} of pairs" + "".join(f", {k.replace('_', ' ')} {acc(row[k])}" for k in names)
                    if row["pairs"] else "no pairs")
        lines.append("- **Decided by** (share of decided pairs; accuracy on them): " + "; ".join(
            f"{s}: " + ", ".join(f"{r} {reason_cell(decided[s][r])}" for r in DECIDERS if r in decided[s])
            for s in splits if s in decided))
    gen = {s: g for s, g in diag.get("generation", {}).items() if g.get("pairs")}
    if gen:
        lines.append("- **Free generation** (said comparable on decided pairs; accuracy where it commits; says 1 / "
                     "truth 1; its success claims true; verdict follows its claims): " + "; ".join(
                         f"{s} {g['said_tie']:.2f}; {acc(g['committed'])}; {g['says_1']:.2f} / {g['truth_1']:.2f}; "
                         f"{g.get('claims_true', float('nan')):.2f}; {g.get('follows_claims', float('nan')):.2f}"
                         for s in splits if (g := gen.get(s))))
    vision = diag.get("vision")
    if vision:
        parts = [f"{g} success {v['success_balanced_accuracy']:.2f} (balanced), progress R² {v['progress_r2']:.2f}"
                 for g, v in vision.items() if "success_balanced_accuracy" in v]
        lines.append("- **Vision head** on held-out episodes: " + "; ".join(parts))
    probe = diag.get("feature_probe", {})
    per_task = "; ".join(f"{s} per task " + ", ".join(f"{t} {acc(r)}" for t, r in probe[s]["per_task"].items())
                         for s in splits if s in probe and "per_task" in probe[s] and s != "train")
    lines.append(f"- **Linear probe** on frozen features (vision's ceiling for a linear reader): "
                 f"{per_split(probe)}" + (f" ({per_task})" if per_task else ""))
    if diag.get("frame_reader"):
        lines.append(f"- **Frame reader** (each frame's word from its own features, then the rule): "
                     f"{per_split(diag['frame_reader'])}")
    b = diag.get("binding", {})
    if b:
        lines.append("- **Binding** (answer loss per token, true / swapped / other video): " + "; ".join(
            f"{s} {b[s]['true_answer']:.3f} / {b[s]['swapped_answer']:.3f} / {b[s]['other_answer']:.3f}"
            for s in splits if s in b))
    v = diag.get("verdict_source", {})
    if v:
        lines.append("- **Verdict source** (binary accuracy after the prompt / the true analysis / its own): " + "; ".join(
            f"{s} {acc(v[s].get('after_prompt'))} / {acc(v[s].get('after_truth_analysis'))} / "
            f"{acc(v[s].get('after_own_analysis'))}" for s in splits if s in v))
    return lines
