"""PEBBLE's unsupervised pre-training: a state-entropy reward for the phase before the first feedback.

PEBBLE (Lee et al. 2021, Sec. 4.1) spends the steps after the uniform seed
phase maximising the entropy of the visited states, so that the teacher's
first queries compare segments that differ, instead of the near-identical
segments of a random policy. The entropy is estimated with the particle
(k-nearest-neighbour) estimator: the intrinsic reward of a state is its
distance to its ``k``-th nearest neighbour among the states stored in the
replay, divided by a running standard deviation of those distances
(B-Pref's ``compute_state_entropy`` and ``s_ent_stats``). When the phase
ends the critic is reset, because the reward it learnt is about to change
(``SACAgent.reset_critic``).

Example::

    entropy = StateEntropyReward(k=5)
    batch = replay.sample(256)
    batch.set(("next", "reward"), entropy(batch["next", "observation"], replay.stored("observation")))
"""

from __future__ import annotations

import torch

__all__ = ["StateEntropyReward", "knn_distance"]


@torch.no_grad()
def knn_distance(x: torch.Tensor, reference: torch.Tensor, k: int, *, chunk: int = 4096) -> torch.Tensor:
    """Euclidean distance from each row of ``x`` ``(B, D)`` to its ``k``-th nearest row of ``reference`` ``(N, D)``.

    ``x`` is usually drawn from ``reference`` itself, so its own row (distance 0)
    counts as the first neighbour, as in B-Pref (``kthvalue(k + 1)`` there over
    the buffer including the state; here ``k`` includes it). Computed in
    chunks of ``chunk`` reference rows, keeping the ``k`` smallest so far.
    """
    if x.ndim != 2 or reference.ndim != 2 or x.shape[1] != reference.shape[1]:
        raise ValueError(f"knn_distance needs (B, D) and (N, D) with the same D, got {tuple(x.shape)} and "
                         f"{tuple(reference.shape)}")
    if not 1 <= k <= len(reference):
        raise ValueError(f"k = {k} neighbours need at least k reference states; the replay holds {len(reference)}")
    x, best = x.float(), None
    for start in range(0, len(reference), chunk):
        d = torch.cdist(x, reference[start:start + chunk].float(), compute_mode="donot_use_mm_for_euclid_dist")
        best = d if best is None else torch.cat([best, d], 1)
        best = best.topk(min(k, best.shape[1]), dim=1, largest=False).values
    return best.max(1).values


class StateEntropyReward:
    """The normalised k-NN state-entropy reward ``dist_k(s) / std`` (``(B, 1)``), with B-Pref's running std.

    Args:
        k: the neighbour whose distance is the entropy estimate (B-Pref: 5, the state itself excluded;
            here the state counts, so the default 6 is the same estimate).
    """

    def __init__(self, k: int = 6) -> None:
        if k < 2:
            raise ValueError(f"k must be >= 2 (the state itself is its first neighbour), got {k}")
        self.k = int(k)
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    @property
    def std(self) -> float:
        return (self.m2 / max(1, self.count - 1)) ** 0.5 if self.count > 1 else 1.0

    def _update(self, values: torch.Tensor) -> None:
        """Chan et al.'s parallel update of the running mean / variance with a batch of values."""
        n = values.numel()
        if not n:
            return
        mean, m2 = float(values.mean()), float(((values - values.mean()) ** 2).sum())
        total = self.count + n
        delta = mean - self.mean
        self.mean += delta * n / total
        self.m2 += m2 + delta * delta * self.count * n / total
        self.count = total

    def __call__(self, states: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        dist = knn_distance(states, reference, self.k)
        self._update(dist)
        return (dist / max(self.std, 1e-8)).unsqueeze(1)

    def state_dict(self) -> dict:
        """JSON-ready running statistics (saved in the loop's counters, so a resumed run keeps them)."""
        return {"k": self.k, "count": self.count, "mean": self.mean, "m2": self.m2}

    def load_state_dict(self, state: dict) -> None:
        if int(state["k"]) != self.k:
            raise ValueError(f"state-entropy statistics of k = {state['k']}, this reward uses k = {self.k}")
        self.count, self.mean, self.m2 = int(state["count"]), float(state["mean"]), float(state["m2"])
