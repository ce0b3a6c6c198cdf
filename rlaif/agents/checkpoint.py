"""Checkpoints of a policy-learning run that a SIGKILL cannot corrupt and that load without pickle.

``root/latest/`` holds ``agent.pt`` (the loss module's and policy's state
dicts and the optimizers'; tensors, numbers and strings only, loaded with
``torch.load(weights_only=True)``, so a tampered file is refused rather than
executed), ``rng.pt`` (torch's generator state, a uint8 tensor), ``rng.json``
(numpy's Mersenne-Twister state), ``state.json`` (the loop's counters) and
``replay/`` (:meth:`FrameReplay.dumps`). It is written whole into a
temporary directory and swapped in (:func:`rlaif.utils.io.atomic_dir`).
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import torch

from rlaif.utils.io import atomic_dir

__all__ = ["CheckpointError", "save_checkpoint", "latest_checkpoint", "load_checkpoint"]


class CheckpointError(ValueError):
    """A checkpoint is unreadable, or holds something other than tensors and plain data."""


def _agent_state(agent) -> dict:
    state = {"loss": agent.loss.state_dict(), "optimizers": {k: o.state_dict() for k, o in agent.optimizers().items()}}
    if hasattr(agent, "policy") and hasattr(agent.policy, "state_dict"):
        state["policy"] = agent.policy.state_dict()
    return state


def save_checkpoint(root: str | Path, agent, replay, counters: dict) -> Path:
    """Write ``root/latest`` whole (temporary directory, then renames), so a kill leaves a readable checkpoint."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        torch.save(_agent_state(agent), tmp / "agent.pt")
        replay.dumps(tmp / "replay")
        torch.save({"torch": torch.get_rng_state()}, tmp / "rng.pt")
        kind, keys, pos, has_gauss, cached = np.random.get_state()
        (tmp / "rng.json").write_text(json.dumps({"numpy": [kind, keys.tolist(), int(pos), int(has_gauss),
                                                            float(cached)]}))
        (tmp / "state.json").write_text(json.dumps(counters))

    return atomic_dir(root / "latest", write)


def latest_checkpoint(root: str | Path) -> Path | None:
    """``root/latest`` (or the previous one, when a kill fell between the two renames), if any."""
    root = Path(root)
    for p in (root / "latest", root / "latest.old"):
        if (p / "state.json").exists():
            return p
    return None


def _load_tensors(path: Path):
    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path} holds objects other than tensors and plain data, and was not loaded "
                              f"(a checkpoint from another program, or tampered with): {str(exc)[:200]}") from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise CheckpointError(f"{path} is unreadable ({exc}); delete the checkpoint directory to start the run "
                              "afresh") from None


def load_checkpoint(path: str | Path, agent, replay) -> dict:
    """Restore agent, optimizers, replay and random generators from ``path``; return the loop's counters."""
    path = Path(path)
    state = _load_tensors(path / "agent.pt")
    agent.loss.load_state_dict(state["loss"])
    for k, o in agent.optimizers().items():
        o.load_state_dict(state["optimizers"][k])
    if "policy" in state:
        agent.policy.load_state_dict(state["policy"])
    replay.loads(path / "replay")
    torch.set_rng_state(_load_tensors(path / "rng.pt")["torch"])
    kind, keys, pos, has_gauss, cached = json.loads((path / "rng.json").read_text())["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    return json.loads((path / "state.json").read_text())
