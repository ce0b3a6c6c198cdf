"""A teacher's answer on one segment pair: the label type every critic backend returns.

Below both :mod:`rlaif.critic` (whose :class:`~rlaif.critic.backend.CriticGPTBackend` answers with it) and
:mod:`rlaif.reward` (whose :class:`~rlaif.reward.CriticLabeller` collects the answers), so neither imports the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["ABSTAIN", "Label"]


@dataclass(frozen=True)
class Label:
    """One backend answer: ``preference`` is NaN when the critic abstained.

    ``preference`` follows the pair contract: 1.0 when ``segment_1`` is better, 0.0 when ``segment_0`` is, 0.5
    for "equally good"; ``text`` is the critic's reply, where there is one.

    Examples:
        >>> Label(1.0, "Answer: 2").abstained, Label(ABSTAIN).abstained
        (False, True)
    """

    preference: float
    text: str | None = None

    @property
    def abstained(self) -> bool:
        return math.isnan(self.preference)


ABSTAIN = float("nan")
"""The ``preference`` of an abstention (NaN)."""
