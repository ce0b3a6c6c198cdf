"""Preference reward learning during policy training, as PEBBLE runs it (Lee et al. 2021; B-Pref).

Every ``every`` env steps (from ``first_query`` on, until ``budget`` labels
are spent) :class:`OnlineFeedback`:

1. draws ``candidate_factor x pairs_per_query`` segment pairs of ``segment``
   steps from the agent's own replay (:meth:`~rlaif.agents.FrameReplay.sample_segments`),
   with what the reward model reads (frames, or states and actions) and, when the
   teacher looks at the video, the frames (or, with a ``renderer``, nothing more: the
   frames the teacher is shown of the chosen pairs are rendered from the replay's
   simulator states in step 3, each distinct row once);
2. keeps ``pairs_per_query`` of them by the selection rule of B-Pref (the first
   round uniformly, while the reward model is untrained, as PEBBLE does):
   ``uniform``, ``disagreement`` (largest standard deviation of the ensemble
   members' ``P[segment_1 > segment_0]``) or ``entropy`` (largest binary
   entropy of the ensemble's mean ``P``);
3. asks the teacher (a :class:`~rlaif.reward.CriticLabeller`: CriticGPT, the
   oracle with B-Pref's noise modes, or a remote endpoint) through its label
   cache, so a pair is never asked twice, also across a SIGKILL and resume;
4. trains the reward ensemble with :class:`~rlaif.reward.PreferenceLoss` on
   every label so far, until its training accuracy reaches
   ``target_accuracy`` or ``max_epochs`` passes (PEBBLE: 97%);
5. relabels the whole replay with the new reward (:meth:`~rlaif.agents.FrameReplay.relabel`),
   standardised and scaled to ``reward_std`` per step when ``normalise`` is set.

Each round's labelled pairs (the reward model's inputs of both segments, the
teacher's label and the ground truth) are written to ``root/round_XXXX.safetensors``, and the
round's record (labels used, the teacher's agreement with the ground truth,
the reward model's agreement on fresh held-out pairs of the replay, seconds
per label) to ``root/rounds.jsonl``. The ground truth is the noiseless
oracle rule on the simulator's god's-eye keys, so the replay must store
:data:`ORACLE_KEYS` (``FrameReplay.extend_batch(batch, extra_keys=ORACLE_KEYS)``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from rlaif.reward.labeller import CriticLabeller, OracleBackend
from rlaif.reward.model import RewardModel, fit_reward_norm, load_reward_model, save_reward_model
from rlaif.reward.training import agreement, label_agreement, preference_epoch
from rlaif.utils.io import atomic_dir, atomic_save_tensors, atomic_write_text

__all__ = ["ORACLE_KEYS", "SELECTIONS", "FeedbackConfig", "OnlineFeedback", "draw_segment_pairs", "select_pairs",
           "train_on_labels"]

ORACLE_KEYS = ("env_reward", "success", ("info", "obj_to_target"), ("info", "grasp_success"),
               ("info", "near_object"))
"""Per-step god's-eye entries (read under ``"next"``) the oracle rule needs in each segment."""

ORACLE_REDUCE = {"success": "max", "env_reward": "mean"}
"""How a segment frame's steps are summarised (success at any of them, their mean reward, the rest: the last)."""

SELECTIONS = ("uniform", "disagreement", "entropy")


@dataclass
class FeedbackConfig:
    """When and how the teacher is asked, and how the reward model is refit (env steps throughout)."""

    first_query: int = 1000
    """Env steps before the first query (PEBBLE: after its seed / unsupervised phase)."""
    every: int = 1000
    """Env steps between queries."""
    pairs_per_query: int = 32
    budget: int = 256
    """Total labels; queries stop when it is spent."""
    segment: int = 25
    """Steps per segment."""
    frame_stride: int = 1
    """Steps per segment frame: the teacher and the reward model see ``segment // frame_stride`` frames (the
    god's-eye keys are reduced over each frame's steps, as the trajectory store keeps them)."""
    selection: str = "disagreement"
    first_round_uniform: bool = True
    """Draw the first round's pairs uniformly whatever ``selection`` says (PEBBLE: an untrained ensemble's
    disagreement is noise)."""
    candidate_factor: int = 4
    """Candidates drawn per kept pair for ``disagreement`` / ``entropy`` (B-Pref's ``large_batch``)."""
    window: int | None = None
    """Draw the query candidates from the latest ``window`` env steps of each replay stream only (PEBBLE queries
    the last ``max_size`` = 100 episodes, a small part of its 1M-step runs; late in a run the agent's recent
    segments are the near-success ones whose order it still needs). None: the whole replay."""
    max_epochs: int = 20
    target_accuracy: float = 0.97
    fit_frames: int | None = None
    """Train each update on windows of this many consecutive frames of each segment (SURF's temporal cropping;
    the cost of a pass scales with it; the accuracy that ends an update is then measured on windows). None: whole
    segments (PEBBLE)."""
    batch_size: int = 32
    lr: float = 3e-4
    heldout_pairs: int = 128
    """Fresh replay pairs per round on which the updated reward model is scored against the ground truth."""
    normalise: bool = False
    """Standardise the reward the agent gets (the replay's relabels and new transitions) to mean 0 and standard
    deviation ``reward_std`` over the labelled segments' steps, refitted after every update. The Bradley-Terry
    fit fixes a reward only up to its scale, and the tanh-bounded ensemble's per-step rewards come out far
    smaller than Meta-World's dense reward, too small beside SAC's entropy bonus. Query selection and the
    agreements are unchanged by it (a positive affine map keeps every ordering)."""
    reward_std: float = 1.0
    """With ``normalise``: the per-step standard deviation of the reward the agent gets (choose it near the
    scale its learning rates and initial temperature were tuned for, e.g. the dense reward's)."""
    reward_scale: float = 1.0
    """Without ``normalise``: the agent gets ``reward_scale`` times the ensemble's mean reward, a fixed map (the
    members' tanh bounds it to +-``reward_scale`` per step; 5 spans Meta-World's dense range of 10). Unlike the
    standardisation it does not grow a barely separated early reward to a set spread, and no refit moves it."""

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {', '.join(SELECTIONS)}, got {self.selection!r}")
        for k in ("every", "pairs_per_query", "budget", "segment", "frame_stride", "candidate_factor", "max_epochs",
                  "batch_size"):
            if getattr(self, k) < 1:
                raise ValueError(f"feedback {k} must be >= 1, got {getattr(self, k)}")
        if self.segment % self.frame_stride:
            raise ValueError(f"the segment ({self.segment} steps) must be a multiple of frame_stride "
                             f"({self.frame_stride})")
        if self.fit_frames is not None and not 1 <= self.fit_frames <= self.segment // self.frame_stride:
            raise ValueError(f"fit_frames must lie in [1, {self.segment // self.frame_stride}] (the segment's "
                             f"frames), got {self.fit_frames}")
        if self.window is not None and self.window < self.segment:
            raise ValueError(f"feedback window ({self.window} steps) must hold one segment ({self.segment} steps)")
        if self.heldout_pairs < 0:
            raise ValueError(f"feedback heldout_pairs must be >= 0, got {self.heldout_pairs}")
        if self.first_query < self.segment:
            raise ValueError(f"the first query (step {self.first_query}) comes before one segment ({self.segment} "
                             "steps) can be stored; start feedback later or use shorter segments")
        if not 0.0 < self.target_accuracy <= 1.0:
            raise ValueError(f"target_accuracy must lie in (0, 1], got {self.target_accuracy}")
        if not self.reward_std > 0:
            raise ValueError(f"reward_std must be > 0, got {self.reward_std}")
        if not self.reward_scale > 0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")


def _member_probabilities(model: RewardModel, pairs: TensorDict, chunk: int = 64) -> torch.Tensor:
    """``P[segment_1 > segment_0]`` per ensemble member, ``[E, N]``."""
    out = []
    with torch.no_grad():
        for i in range(0, pairs.shape[0], chunk):
            sub = pairs[i:i + chunk]
            r0 = model.fast_members(model.input_of(sub["segment_0"])).squeeze(-1).sum(-1)
            r1 = model.fast_members(model.input_of(sub["segment_1"])).squeeze(-1).sum(-1)
            out.append(torch.sigmoid(r1 - r0))
    return torch.cat(out, 1)


def draw_segment_pairs(replay, n: int, segment: int, *, stride: int, generator: torch.Generator,
                       env_reward_scale: float = 1.0, keys=None, window: int | None = None) -> TensorDict:
    """``n`` query candidates from ``replay`` as the online rounds draw them: pairs of ``segment``-step segments
    (``FrameReplay.sample_segments``) with the per-step ``keys`` every ``stride`` steps (default: the replay's
    frames) and the oracle's god's-eye keys (:data:`ORACLE_KEYS`, reduced per frame by :data:`ORACLE_REDUCE`),
    the stored ``env_reward`` multiplied by ``env_reward_scale`` (``1 / action_repeat``: one step's reward, as
    the rule expects); ``window``: from each stream's latest ``window`` steps only."""
    pairs = replay.sample_segments(n, segment, generator=generator, extra_keys=ORACLE_KEYS, stride=stride,
                                   reduce=ORACLE_REDUCE, keys=keys, window=window)
    for seg in ("segment_0", "segment_1"):
        pairs[seg, "next", "env_reward"] = pairs[seg, "next", "env_reward"] * env_reward_scale
    return pairs


def select_pairs(model: RewardModel, candidates: TensorDict, n: int, method: str) -> torch.Tensor:
    """Indices of the ``n`` candidates to ask about (B-Pref's uniform / disagreement / entropy sampling)."""
    if method not in SELECTIONS:
        raise ValueError(f"selection must be one of {', '.join(SELECTIONS)}, got {method!r}")
    n = min(n, candidates.shape[0])
    if method == "uniform":
        return torch.arange(n)
    p = _member_probabilities(model, candidates)
    if method == "disagreement":
        score = p.std(0) if p.shape[0] > 1 else torch.zeros(p.shape[1])
    else:
        m = p.mean(0).clamp(1e-6, 1 - 1e-6)
        score = -(m * m.log() + (1 - m) * (1 - m).log())
    return score.argsort(descending=True)[:n]


def train_on_labels(model: RewardModel, optim: torch.optim.Optimizer, pairs: TensorDict, *, max_epochs: int,
                    target_accuracy: float, batch_size: int, generator: torch.Generator,
                    crop: int | None = None) -> dict:
    """PEBBLE's reward update: passes over every labelled pair until the training accuracy reaches the target
    (``crop``: on SURF's temporal windows of that many frames, :func:`~rlaif.reward.training.temporal_crop`)."""
    if not bool((~torch.isnan(pairs["preference"])).any()):
        return {"epochs": 0, "loss": float("nan"), "train_accuracy": float("nan")}
    for epoch in range(max_epochs):
        fit = preference_epoch(model, optim, pairs, batch_size=batch_size, generator=generator, crop=crop)
        if not math.isnan(fit["accuracy"]) and fit["accuracy"] >= target_accuracy:
            break
    return {"epochs": epoch + 1, "loss": fit["loss"], "train_accuracy": fit["accuracy"]}


def _truth(pairs: TensorDict) -> torch.Tensor:
    """The noiseless dataset rule's labels (the ground truth of the logs), from the god's-eye keys alone."""
    n = pairs.shape[0]
    labels = OracleBackend().label(pairs, [""] * n, ("segment_0", "segment_1"), None)
    return torch.tensor([lab.preference for lab in labels], dtype=torch.float32)


class OnlineFeedback:
    """The teacher-in-the-loop reward of a policy run; see the module docstring for the loop.

    Args:
        config: the schedule, selection and reward-model update (:class:`FeedbackConfig`).
        labeller: the teacher, with its label cache in the run directory.
        root: where rounds, the reward model and its optimizer live (``OUT/feedback``).

    Keyword Args:
        model: the reward ensemble to refine (a fresh one, or an offline ``rlaif train-reward`` model: the
            paper's warm start).
        frames: the reward model's input contract, saved with it.
        seed: seeds the pair draws (per round, so a resumed run draws the same pairs again).
        env_reward_scale: multiplies the stored ``env_reward`` before the oracle reads it (``1 /
            action_repeat``: the env sums the dense reward over repeated actions, the rule expects one step's).
        renderer: frames ``[..., 3, H, W]`` of simulator states ``[..., D]`` (a :class:`~rlaif.envs.StateRenderer`)
            for a teacher that watches the video while the replay keeps ``sim_state`` and no frames: only the
            frames it is shown of the pairs it is asked about are rendered (the run renders no step).
        shown_frames: with ``renderer``, the frames of each segment the teacher is shown, evenly spaced as
            :class:`~rlaif.critic.backend.CriticGPTBackend` picks them (default: the labeller's backend's
            ``num_frames``, else every frame of the segment).
    """

    def __init__(self, config: FeedbackConfig, labeller: CriticLabeller, root: str | Path, *, model: RewardModel,
                 frames: dict | None = None, seed: int = 0, env_reward_scale: float = 1.0, renderer=None,
                 shown_frames: int | None = None) -> None:
        self.config, self.labeller, self.root = config, labeller, Path(root)
        self.env_reward_scale = env_reward_scale
        self.model, self.frames, self.seed = model.eval(), frames, seed
        teacher_frames = getattr(labeller.backend, "reads_frames", True)
        if renderer is not None and not teacher_frames:
            raise ValueError("OnlineFeedback: a renderer is for a teacher that watches the video; this teacher "
                             f"({labeller.backend.name}) reads the simulator's keys")
        backend_frames = getattr(labeller.backend, "num_frames", None)
        if renderer is not None and shown_frames and backend_frames and shown_frames != backend_frames:
            raise ValueError(f"OnlineFeedback: shown_frames {shown_frames} is not the teacher's {backend_frames} "
                             "frames a segment (it would subsample the rendered frames again, at other rows)")
        self.renderer = renderer
        self.shown_frames = shown_frames or backend_frames
        stored_frames = teacher_frames and renderer is None
        self.keys = list(dict.fromkeys([*(["pixels"] if stored_frames else []), *model.in_keys]))
        """The per-step entries each query candidate carries: the reward model's inputs, and the frames when
        the teacher watches the video (the replay must store them)."""
        self.optim = torch.optim.Adam(model.trainable_parameters(), lr=config.lr)
        self.rounds: list[dict] = []
        self.labelled: TensorDict | None = None
        self.norm = {"loc": 0.0, "scale": 1.0 / config.reward_scale}
        """The affine map ``(raw - loc) / scale`` of :meth:`reward` (``raw * config.reward_scale`` unless
        ``config.normalise``)."""

    # ------------------------------------------------------------ schedule
    @property
    def labels_used(self) -> int:
        return sum(r["queried"] for r in self.rounds)

    def due(self, step: int) -> bool:
        """A query is due at env step ``step`` (the budget is not spent and the round's time has come)."""
        return (self.labels_used < self.config.budget
                and step >= self.config.first_query + len(self.rounds) * self.config.every)

    def reward(self, steps: TensorDictBase) -> torch.Tensor:
        """The current reward of steps ``[...]`` (a TensorDict with the model's :attr:`~RewardModel.in_keys`:
        the frame, or the state and action, each step reached): ``[..., 1]``, mapped by :attr:`norm`."""
        x = self.model.input_of(steps)
        d = self.model.event_dims
        with torch.no_grad():
            raw = self.model.predict(x.reshape(-1, *x.shape[x.ndim - d:])).reshape(*x.shape[:x.ndim - d], 1)
        return (raw - self.norm["loc"]) / self.norm["scale"]

    def transition_reward(self, batch: TensorDictBase) -> torch.Tensor:
        """:meth:`reward` of a collector batch's transitions: the ``("next", ...)`` frame or state each reached,
        with the transition's ``action``."""
        steps = batch.get("next").select(*(k for k in self.model.in_keys if k != "action"))
        if "action" in self.model.in_keys:
            steps.set("action", batch.get("action"))
        return self.reward(steps)

    def labelled_norm(self, max_frames: int = 4096) -> dict:
        """The raw reward's mean and standard deviation over the labelled segments' steps (at most
        ``max_frames``, drawn without replacement by a generator seeded per round)."""
        inputs = torch.cat([self.model.input_of(self.labelled["segment_0"]),
                            self.model.input_of(self.labelled["segment_1"])])
        return fit_reward_norm(self.model.predict, inputs, max_frames=max_frames,
                               seed=self.seed * 31 + len(self.rounds), event_dims=self.model.event_dims)

    def fit_norm(self) -> dict:
        """Refit :attr:`norm` to :meth:`labelled_norm` scaled to ``config.reward_std`` (when ``config.normalise``;
        else it stays the fixed ``config.reward_scale``)."""
        if self.config.normalise and self.labelled is not None:
            norm = self.labelled_norm()
            self.norm = {"loc": norm["loc"], "scale": norm["scale"] / self.config.reward_std}
        return self.norm

    # --------------------------------------------------------------- query
    def _draw(self, replay, n: int, generator: torch.Generator, window: int | None = None) -> TensorDict:
        return draw_segment_pairs(replay, n, self.config.segment, stride=self.config.frame_stride,
                                  generator=generator, env_reward_scale=self.env_reward_scale, keys=self.keys,
                                  window=window)

    def query(self, replay, step: int) -> dict:
        """One round: draw, select, ask, refit, relabel ``replay``. Returns (and appends to ``rounds.jsonl``)
        the round's record."""
        cfg, n_round = self.config, len(self.rounds)
        n = min(cfg.pairs_per_query, cfg.budget - self.labels_used)
        gen = torch.Generator().manual_seed(self.seed * 100_003 + n_round)
        selection = "uniform" if cfg.first_round_uniform and n_round == 0 else cfg.selection
        pool = n if selection == "uniform" else n * cfg.candidate_factor
        candidates = self._draw(replay, pool, gen, window=cfg.window)
        chosen = candidates[select_pairs(self.model, candidates, n, selection)]
        calls_before = self.labeller.backend_calls
        start = time.perf_counter()
        asked_about = self.shown(replay, chosen) if self.renderer is not None else chosen.clone()
        render_seconds = time.perf_counter() - start if self.renderer is not None else 0.0
        start = time.perf_counter()
        answered = self.labeller(asked_about)
        seconds = time.perf_counter() - start
        asked = self.labeller.backend_calls - calls_before
        truth = _truth(chosen)
        label = answered["preference"]
        dense = chosen.get(("segment_0", "next", "env_reward"))  # one Meta-World step's reward (env_reward_scale)
        dense_std = float(dense.std() / self.env_reward_scale) if dense.numel() > 1 else float("nan")
        teacher = label_agreement(label, answered["abstained"], truth)
        new = TensorDict(batch_size=[n])
        for seg in ("segment_0", "segment_1"):
            for k in self.model.in_keys:
                new.set((seg, k), chosen.get((seg, k)))
        new.set("preference", label)
        new.set("truth", truth)
        self._save_round(n_round, new)
        self.labelled = new if self.labelled is None else torch.cat([self.labelled, new])
        fit = train_on_labels(self.model, self.optim, self.labelled, max_epochs=cfg.max_epochs,
                              target_accuracy=cfg.target_accuracy, batch_size=cfg.batch_size,
                              generator=torch.Generator().manual_seed(self.seed * 7 + n_round), crop=cfg.fit_frames)
        self.fit_norm()
        relabelled = replay.relabel(self.reward)
        heldout, heldout_pairs, heldout_teacher = float("nan"), 0, None
        if cfg.heldout_pairs:
            gen_h = torch.Generator().manual_seed(10_000_019 + self.seed * 100_003 + n_round)
            pairs = self._draw(replay, cfg.heldout_pairs, gen_h)
            truth_h = _truth(pairs)
            heldout, heldout_pairs = agreement(self.model, pairs, truth_h), int((truth_h != 0.5).sum())
            heldout_teacher = self._teacher_agreement(pairs)
        so_far = label_agreement(self.labelled["preference"], torch.isnan(self.labelled["preference"]),
                                 self.labelled["truth"])
        record = {
            "round": n_round, "step": step, "queried": n, "labels_total": self.labels_used + n,
            "teacher_calls": asked, "abstained": int(answered["abstained"].sum()),
            "teacher_agreement": teacher["agreement"], "teacher_decided": teacher["decided"],
            "teacher_agreement_where_both_decide": teacher["agreement_where_both_decide"],
            "teacher_ties_on_decided": teacher["ties_on_decided"],
            "teacher_agreement_all_labels": so_far["agreement"],
            "seconds_per_label": seconds / asked if asked else 0.0, "render_seconds": render_seconds,
            "selection": selection,
            "fit_epochs": fit["epochs"], "fit_loss": fit["loss"], "fit_accuracy": fit["train_accuracy"],
            "heldout_agreement": heldout, "heldout_decided": heldout_pairs, "relabelled_rows": relabelled,
            "heldout_teacher_agreement": heldout_teacher,
            "label_mean": float(label[~answered["abstained"]].mean()) if bool((~answered["abstained"]).any()) else None,
            "reward_norm": dict(self.norm),
            "dense_reward_std": dense_std, "reward_std": self._agent_reward_std(chosen),
        }
        self.rounds.append(record)
        with open(self.root / "rounds.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        return record

    def shown(self, replay, pairs: TensorDict) -> TensorDict:
        """What a video teacher is shown of ``pairs`` (drawn by :meth:`_draw`, with their ``index``): each
        segment's :attr:`shown_frames` frames as ``(segment_i, "pixels")`` ``[N, K, 3, H, W]``, rendered from
        the replay's ``sim_state`` at those rows by :attr:`renderer`, every distinct row once (the segments of
        a round overlap)."""
        if "sim_state" not in replay.obs_keys:
            raise ValueError("OnlineFeedback: the renderer draws the teacher's frames from the replay's simulator "
                             f"states, but the replay keeps {list(replay.obs_keys)}; build it with sim_state=True "
                             "(make_policy_replay(..., sim_state=True))")
        n_frames = self.config.segment // self.config.frame_stride
        k = min(self.shown_frames or n_frames, n_frames)
        at = torch.linspace(0, n_frames - 1, k).round().long()  # as CriticGPTBackend subsamples a segment
        offsets = at * self.config.frame_stride + self.config.frame_stride - 1  # sample_segments' frame rows
        ids = pairs.get("index").unsqueeze(-1) + offsets  # [N, 2, K]
        distinct, inverse = ids.unique(return_inverse=True)
        frames = self.renderer(replay.rows(distinct, ["sim_state"]).get("sim_state"))[inverse]
        out = TensorDict(batch_size=pairs.batch_size)
        for i, seg in enumerate(("segment_0", "segment_1")):
            out.set(seg, TensorDict({"pixels": frames[:, i]}, batch_size=[pairs.shape[0], k]))
        return out

    def _teacher_agreement(self, pairs: TensorDict) -> float | None:
        """The reward model's agreement on held-out ``pairs`` with the teacher's own rule, when asking it costs
        nothing (a teacher that reads no frames: the oracles; not cached); None for a critic."""
        backend = self.labeller.backend
        if getattr(backend, "reads_frames", True):
            return None
        from rlaif.reward.labeller import pair_hashes

        hashes = pair_hashes(pairs, tuple(self.labeller.in_keys), backend.name)
        labels = backend.label(pairs, hashes, ("segment_0", "segment_1"), self.labeller.pixels_key)
        return agreement(self.model, pairs, torch.tensor([lab.preference for lab in labels], dtype=torch.float32))

    def _agent_reward_std(self, pairs: TensorDict) -> float:
        """The standard deviation per env step of the reward the agent now gets, over ``pairs``' first segments
        (beside ``dense_reward_std``, the env's dense reward per env step on the same steps)."""
        r = self.reward(pairs.get("segment_0"))
        return float(r.std()) if r.numel() > 1 else float("nan")

    # --------------------------------------------------------- persistence
    def _save_round(self, n_round: int, pairs: TensorDict) -> None:
        tensors = {"/".join(k): v.contiguous() for k, v in pairs.items(include_nested=True, leaves_only=True)
                   if isinstance(k, tuple)}
        tensors.update(preference=pairs["preference"].contiguous(), truth=pairs["truth"].contiguous())
        atomic_save_tensors(self.root / f"round_{n_round:04d}.safetensors", tensors)

    @staticmethod
    def load_round(path: str | Path) -> TensorDict:
        """One saved round's labelled pairs (``OUT/feedback/round_XXXX.safetensors``): the segments' reward-model
        inputs, ``preference`` (the teacher's) and ``truth`` (the rule's), ``[N]``; no pickle."""
        from safetensors.torch import load_file

        t = load_file(str(path))
        n = t["preference"].shape[0]
        out = TensorDict(batch_size=[n])
        for k, v in t.items():
            out.set(tuple(k.split("/")), v)
        return out

    def state_dir(self) -> Path:
        return self.root / "state"

    def save(self) -> None:
        """Write the reward model, its optimizer and the finished rounds (``root/state``, atomically)."""
        def write(tmp: Path) -> None:
            save_reward_model(tmp / "reward_model", self.model, extra={"online": asdict(self.config),
                                                                       "critic": self.labeller.backend.name,
                                                                       "reward_norm": self.norm},
                              frames=self.frames)
            torch.save(self.optim.state_dict(), tmp / "optimizer.pt")
            (tmp / "rounds.json").write_text(json.dumps(self.rounds))

        self.root.mkdir(parents=True, exist_ok=True)
        atomic_dir(self.state_dir(), write)

    def load(self) -> bool:
        """Restore what :meth:`save` wrote (and the rounds' labelled pairs); ``False`` if nothing was saved."""
        state = self.state_dir()
        if not (state / "rounds.json").exists():
            return False
        self.model.load_state_dict(load_reward_model(state / "reward_model").state_dict())
        self.model.eval()
        self.optim.load_state_dict(torch.load(state / "optimizer.pt", weights_only=True))
        self.rounds = json.loads((state / "rounds.json").read_text())
        parts = [self.load_round(self.root / f"round_{r:04d}.safetensors") for r in range(len(self.rounds))]
        self.labelled = torch.cat(parts) if parts else None
        self.norm = json.loads((state / "reward_model" / "model.json").read_text()).get("reward_norm", self.norm)
        # rounds.jsonl is a log: keep the rounds this state holds (a kill after a round's line, before its save)
        atomic_write_text(self.root / "rounds.jsonl", "".join(json.dumps(r) + "\n" for r in self.rounds))
        return True

    def save_final(self, path: str | Path) -> Path:
        """The final reward model, usable as ``rlaif train-policy --reward reward_model --reward-model PATH``
        (with ``--reward-normalise``: its ``reward_norm``, the mean and std over the labelled frames, is saved
        whether or not this run standardised its reward)."""
        norm = self.labelled_norm() if not self.config.normalise and self.labelled is not None else self.norm
        return save_reward_model(path, self.model, extra={"online": asdict(self.config),
                                                          "critic": self.labeller.backend.name,
                                                          "labels": self.labels_used, "reward_norm": norm},
                                 frames=self.frames)
