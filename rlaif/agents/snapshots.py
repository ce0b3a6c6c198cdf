"""Policy snapshots: a SAC run's actor saved at every evaluation, to roll out trajectories from every stage of training.

The seed paper collects the critic's trajectories "from SAC policies saved at different stages of training", so the
critic sees the kind of behaviour it later judges: an agent that wanders, half-reaches, succeeds late. The graded
scripted experts (:class:`~rlaif.collect.GradedExpertPolicy`) are a substitute for that. With snapshots the store
can hold both:

1. ``rlaif train-policy --agent sac --policy-snapshots`` writes ``OUT/policies/frame_XXXXXXX.safetensors`` at each
   evaluation, frame 0 (the untrained actor) included: the policy's weights, and as safetensors metadata the
   task, the frame, the run's total frames, that evaluation's success rate and what rebuilds the actor
   (observation size, width, depth, action repeat). Each file is written whole (temporary name, then a rename).
2. ``rlaif collect --policy snapshots:DIR`` rolls them out: an episode of quality ``q`` is played by the snapshot
   of its task at the stage (``frame / total_frames``) nearest ``q``, drawn from the runs under ``DIR`` by the
   episode's seed; the actor's action is sampled (as the agent acts while it trains) with the episode's own
   generator and held for the run's action repeat, so a store recorded at action repeat 1 sees the agent's own
   dynamics.

Only state agents (SAC) are snapshotted: a DrQ-v2 policy reads rendered frame stacks, which the collector does not
render at every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from rlaif.utils.io import atomic_write_bytes

__all__ = ["SNAPSHOT_DIR", "SnapshotFactory", "SnapshotInfo", "SnapshotPolicy", "actor_shape", "find_snapshots",
           "load_policy_snapshot", "pick_snapshot", "read_snapshot_info", "save_policy_snapshot"]

SNAPSHOT_DIR = "policies"
"""The directory of a run's snapshots, below its output directory."""

_META_KEYS = ("task", "agent", "frame", "total_frames", "success_rate", "obs_dim", "action_dim", "hidden", "depth",
              "action_repeat")
_RUN_KEYS = ("task", "total_frames", "action_repeat")
"""What the run gives :func:`save_policy_snapshot`; the actor's shape is read off its layers."""


@dataclass(frozen=True)
class SnapshotInfo:
    """One snapshot's metadata, read without loading its weights."""

    path: Path
    task: str
    frame: int
    total_frames: int
    success_rate: float
    obs_dim: int
    action_dim: int
    hidden: int
    depth: int
    action_repeat: int

    @property
    def stage(self) -> float:
        """How far into its run the snapshot was taken, in [0, 1] (a run's last collector batch may overrun its
        budget: its final snapshot is stage 1)."""
        return min(1.0, self.frame / self.total_frames)


def actor_shape(policy) -> dict[str, int]:
    """``obs_dim``, ``action_dim``, ``hidden`` and ``depth`` of a :func:`~rlaif.agents.sac.make_sac_actor` policy,
    read off its linear layers (the last writes ``loc`` and ``scale``: twice the action size)."""
    linears = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)]
    if len(linears) < 2:
        raise ValueError("a policy snapshot is of a SAC actor (an MLP of at least one hidden layer)")
    return {"obs_dim": linears[0].in_features, "action_dim": linears[-1].out_features // 2,
            "hidden": linears[0].out_features, "depth": len(linears) - 1}


def save_policy_snapshot(root: str | Path, policy, *, frame: int, success_rate: float, meta: dict) -> Path:
    """Write ``policy``'s weights as ``root/frame_XXXXXXX.safetensors``, with ``meta`` (the run's ``task``,
    ``total_frames`` and ``action_repeat``), the ``frame``, the ``success_rate`` and the actor's shape as metadata."""
    from safetensors.torch import save

    missing = [k for k in _RUN_KEYS if k not in meta]
    if missing:
        raise ValueError(f"a policy snapshot needs {', '.join(missing)} in its metadata")
    metadata = {k: str(v) for k, v in {**meta, **actor_shape(policy), "agent": "sac", "frame": int(frame),
                                        "success_rate": float(success_rate)}.items()}
    tensors = {k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()}
    return atomic_write_bytes(Path(root) / f"frame_{int(frame):07d}.safetensors", save(tensors, metadata))


def read_snapshot_info(path: str | Path) -> SnapshotInfo:
    """The metadata of the snapshot at ``path``; a file that is not one is refused with what it lacks."""
    from safetensors import safe_open

    path = Path(path)
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types for a truncated or foreign file
        raise ValueError(f"{path} is not a readable safetensors file ({exc})") from None
    missing = [k for k in _META_KEYS if k not in meta]
    if missing or meta.get("agent") != "sac":
        raise ValueError(f"{path} is not a policy snapshot of `rlaif train-policy --agent sac --policy-snapshots` "
                         f"(its metadata lacks {', '.join(missing) or 'agent=sac'})")
    info = SnapshotInfo(path, meta["task"], int(meta["frame"]), int(meta["total_frames"]),
                        float(meta["success_rate"]), int(meta["obs_dim"]), int(meta["action_dim"]),
                        int(meta["hidden"]), int(meta["depth"]), int(meta["action_repeat"]))
    if info.total_frames < 1 or info.frame < 0:
        raise ValueError(f"{path}: frame {info.frame} of a run of {info.total_frames} frames")
    return info


def find_snapshots(root: str | Path) -> dict[str, list[SnapshotInfo]]:
    """Every snapshot under ``root`` (any depth, in ``policies/`` directories), by task, each task's sorted by
    (run, frame)."""
    found: dict[str, list[SnapshotInfo]] = {}
    for path in sorted(Path(root).rglob(f"{SNAPSHOT_DIR}/frame_*.safetensors")):
        info = read_snapshot_info(path)
        found.setdefault(info.task, []).append(info)
    return found


def pick_snapshot(snapshots: list[SnapshotInfo], stage: float, seed: int) -> SnapshotInfo:
    """The snapshot of one task for an episode of ``stage`` (its quality): one run drawn by ``seed`` among the
    runs that left snapshots, then that run's snapshot whose stage is nearest (the earlier on a tie)."""
    if not snapshots:
        raise ValueError("no snapshots to pick from")
    if not 0.0 <= stage <= 1.0:
        raise ValueError(f"a snapshot's stage lies in [0, 1], got {stage}")
    runs = sorted({s.path.parent for s in snapshots})
    run = runs[seed % len(runs)]
    own = [s for s in snapshots if s.path.parent == run]
    return min(own, key=lambda s: (abs(s.stage - stage), s.frame))


def load_policy_snapshot(info: SnapshotInfo):
    """The SAC actor of a snapshot (TorchRL ``ProbabilisticActor``), weights loaded, in eval mode."""
    from safetensors.torch import load_file
    from torchrl.data import Bounded

    from rlaif.agents.sac import make_sac_actor

    actor = make_sac_actor(info.obs_dim, Bounded(-1.0, 1.0, (info.action_dim,)), hidden=info.hidden, depth=info.depth)
    try:
        actor.load_state_dict(load_file(str(info.path)))
    except RuntimeError as exc:
        raise ValueError(f"{info.path}: its weights do not fit a SAC actor of {info.obs_dim} inputs, "
                         f"{info.depth} x {info.hidden} ({str(exc)[:200]})") from None
    return actor.eval()


class SnapshotPolicy(TensorDictModuleBase):
    """A snapshot's actor as a collection policy: writes ``action`` from ``observation`` (one env, no batch).

    Each action is drawn from the actor's ``TanhNormal`` with this policy's own generator (``sample``; otherwise
    its deterministic action) and held for the snapshot's ``action_repeat`` calls, so one episode's actions
    follow from :meth:`reset`'s seed alone. The collector calls :meth:`reset` before each episode.
    """

    def __init__(self, info: SnapshotInfo, *, sample: bool = True, seed: int = 0,
                 observation_key: str = "observation", action_key: str = "action") -> None:
        super().__init__()
        self.info = info
        self.actor = load_policy_snapshot(info)
        self.sample = bool(sample)
        self.in_keys, self.out_keys = [observation_key], [action_key]
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.generator = torch.Generator().manual_seed(int(seed))
        self._held, self._calls = None, 0

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._calls % self.info.action_repeat == 0:
            dist = self.actor.get_dist(tensordict.select(*self.in_keys).float())
            base = dist.root_dist if hasattr(dist, "root_dist") else dist.base_dist
            z = base.mean
            if self.sample:
                z = z + base.stddev * torch.randn(z.shape, generator=self.generator)
            for t in dist.transforms:  # TorchRL's own tanh (and affine) maps
                z = t(z)
            self._held = z.clamp(-1.0, 1.0).to(torch.float32)
        self._calls += 1
        tensordict.set(self.out_keys[0], self._held.clone())
        return tensordict


class SnapshotFactory:
    """``factory(task, quality, seed)`` for :func:`~rlaif.collect.collect_episodes` (``--policy snapshots:DIR``):
    a :class:`SnapshotPolicy` of the snapshot :func:`pick_snapshot` gives for that task, stage ``quality`` and
    seed. Refuses a ``root`` with no snapshots; ``tasks`` lists the tasks it holds snapshots of."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"snapshots:{root}: no such directory; pass the output directory of `rlaif "
                             "train-policy --agent sac --policy-snapshots` runs (or a directory above several)")
        self.snapshots = find_snapshots(self.root)
        if not self.snapshots:
            raise ValueError(f"snapshots:{root}: no {SNAPSHOT_DIR}/frame_*.safetensors below it; train with "
                             "`rlaif train-policy --agent sac --policy-snapshots` first")
        self.tasks = tuple(sorted(self.snapshots))

    def __call__(self, task: str, quality: float, seed: int) -> SnapshotPolicy:
        if task not in self.snapshots:
            raise ValueError(f"snapshots:{self.root} holds no snapshots of {task} (it has {', '.join(self.tasks)})")
        return SnapshotPolicy(pick_snapshot(self.snapshots[task], quality, seed), seed=seed)
