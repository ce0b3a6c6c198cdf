"""God's-eye outcomes of trajectory segments and the one ground-truth preference rule.

Everything that decides "which of two segments is better" lives here: the
dataset builder uses it to label pairs and pick the hard set, the critic's
evaluation uses it as ground truth, and the oracle labeller of the reward
stage calls it. Conventions (``docs/design.md``):

* a pair is ``(segment_0, segment_1)``, shown to the critic as "trajectory 1"
  and "trajectory 2";
* ``preference`` is 1.0 when segment_1 is better, 0.0 when segment_0 is, 0.5
  for comparable quality;
* the critic's verdict is the digit ``1`` / ``2`` / ``0`` (comparable).

The rule, in order (margins in :class:`PreferenceRule`):

1. a segment that succeeds beats one that does not;
2. if both succeed, the earlier first success wins when the gap exceeds
   ``time_margin`` (a fraction of the segment length), otherwise it is a tie;
3. if both fail, the one with more progress at its end wins when the gap
   exceeds ``progress_margin``, otherwise it is a tie. Progress is Meta-World's
   dense reward (0-10, staged: reach, grasp, move, place) averaged over the
   segment's last steps and divided by 10: it is defined for every task,
   whereas ``obj_to_target`` is constantly 0 on some (door-open, hammer, ...).

A *hard* pair has a winner but is close: both succeed with a time gap within
``hard_factor`` times the margin, or both fail with a progress gap within
``hard_factor`` times the margin (the paper's "comparable quality" pairs).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from tensordict import TensorDictBase

__all__ = [
    "SegmentOutcome",
    "ShownFrames",
    "shown_frames",
    "frame_oracle",
    "PreferenceRule",
    "Comparison",
    "segment_outcome",
    "compare_outcomes",
    "verdict_to_preference",
    "preference_to_verdict",
]


@dataclass(frozen=True)
class SegmentOutcome:
    """What the simulator knows about one segment ``[start, end)`` of an episode."""

    length: int
    """Env steps in the segment."""
    success: bool
    """``success`` was true at some step of the segment."""
    first_success: int
    """1-based step within the segment of the first success; -1 if none."""
    progress: float
    """Mean dense reward over the segment's last ``max(5, length // 10)`` steps, divided by 10 (in [0, 1])."""
    improvement: float
    """``progress`` minus the same measure over the segment's first steps."""
    final_distance: float
    """``obj_to_target`` at the segment's end, in metres (0 on tasks without a distance)."""
    grasp_fraction: float
    """Fraction of steps with ``grasp_success``."""
    near_fraction: float
    """Fraction of steps with ``near_object``."""
    mean_reward: float
    """Mean dense Meta-World reward per step."""

    def to_dict(self) -> dict:
        return asdict(self)


MAX_REWARD = 10.0
"""Meta-World v3's dense reward lies in [0, 10]."""


def segment_outcome(steps: TensorDictBase, start: int = 0, end: int | None = None) -> SegmentOutcome:
    """The outcome of ``steps[start:end]`` of an episode (TorchRL rollout layout).

    Args:
        steps: the episode's ``steps`` TensorDict (``[T]``), as in the trajectory store.
        start, end: the segment, in env steps (``end`` exclusive, ``None`` = to the end).
    """
    total = steps.shape[0]
    end = total if end is None else end
    if not 0 <= start < end <= total:
        raise ValueError(f"segment [{start}, {end}) is outside the episode of {total} steps")
    nxt = steps["next"][start:end]
    success = nxt["success"].reshape(-1)
    first = int(success.float().argmax()) + 1 if bool(success.any()) else -1
    reward = nxt["env_reward"].reshape(-1).float()
    window = max(5, (end - start) // 10)
    late = float(reward[-window:].mean()) / MAX_REWARD
    early = float(reward[:window].mean()) / MAX_REWARD
    return SegmentOutcome(
        length=end - start,
        success=first > 0,
        first_success=first,
        progress=max(0.0, min(1.0, late)),
        improvement=max(-1.0, min(1.0, late - early)),
        final_distance=float(nxt["info", "obj_to_target"][-1]),
        grasp_fraction=float((nxt["info", "grasp_success"] > 0.5).float().mean()),
        near_fraction=float((nxt["info", "near_object"] > 0.5).float().mean()),
        mean_reward=float(reward.mean()),
    )


@dataclass(frozen=True)
class ShownFrames:
    """What the shown frames of a segment can tell: the god's-eye facts at each shown frame's step.

    The frame-grounded analysis text and the *frame oracle* (the rule recomputed
    from these facts alone, the ceiling the frames allow) are built from this.
    """

    steps: tuple[int, ...]
    """Segment-relative env step of each shown frame (0 = the segment's first state)."""
    success: tuple[bool, ...]
    """``success`` at any step since the previous shown frame (the frame's own step for the first)."""
    progress: tuple[float, ...]
    """Dense reward / 10 at each frame's step."""

    @property
    def first_success_frame(self) -> int:
        """1-based index of the first shown frame with success; -1 if none."""
        return next((i + 1 for i, s in enumerate(self.success) if s), -1)

    def to_dict(self) -> dict:
        return {"steps": list(self.steps), "success": list(self.success), "progress": list(self.progress)}

    @classmethod
    def from_dict(cls, d: dict) -> "ShownFrames":
        return cls(tuple(int(x) for x in d["steps"]), tuple(bool(x) for x in d["success"]),
                   tuple(float(x) for x in d["progress"]))


def shown_frames(steps: TensorDictBase, start: int, frame_steps, *, instant: bool = False) -> ShownFrames:
    """The facts of frames showing the states after absolute env steps ``frame_steps`` of a segment at ``start``.

    A frame at absolute step ``t`` shows the state after ``t`` actions, so its
    facts are those of ``steps["next"][t - 1]`` (step 0, the reset state, has
    none: it reads as not successful, with the first step's reward). A frame's
    ``success`` is true when success held at any step since the previous shown
    frame (the dataset's convention: the analysis names a success the frames
    passed); ``instant``: only when it holds in the shown state itself, which is
    all a picture can show (success is often transient under graded policies).
    """
    nxt = steps["next"]
    success = nxt["success"].reshape(-1)
    reward = nxt["env_reward"].reshape(-1).float()
    ts = [int(t) for t in frame_steps]
    out_s, out_p = [], []
    for j, t in enumerate(ts):
        lo = max(0, t - 1 if instant or j == 0 else ts[j - 1])
        hi = max(t, 1)
        out_s.append(bool(success[lo:hi].any()) if t > 0 else False)
        out_p.append(max(0.0, min(1.0, float(reward[hi - 1]) / MAX_REWARD)))
    return ShownFrames(tuple(t - start for t in ts), tuple(out_s), tuple(out_p))


def frame_oracle(a: ShownFrames, b: ShownFrames, rule: "PreferenceRule" = None) -> float:
    """The rule's preference recomputed from the shown frames' facts only (1.0 / 0.0 / 0.5).

    Success = any shown frame succeeds; speed = the first successful shown
    frame (frames one apart are further apart than the rule's time margin at
    the datasets' strides, so any frame gap decides); progress = the last
    shown frame's, with the rule's progress margin.
    """
    rule = rule or PreferenceRule()
    fa, fb = a.first_success_frame, b.first_success_frame
    if (fa > 0) != (fb > 0):
        return 1.0 if fb > 0 else 0.0
    if fa > 0:
        return 0.5 if fa == fb else (1.0 if fb < fa else 0.0)
    gap = b.progress[-1] - a.progress[-1]
    if abs(gap) <= rule.progress_margin:
        return 0.5
    return 1.0 if gap > 0 else 0.0


@dataclass(frozen=True)
class PreferenceRule:
    """Margins of the ground-truth rule (see the module docstring)."""

    time_margin: float = 0.1
    """Both succeed: first-success gaps up to this fraction of the segment length are ties."""
    progress_margin: float = 0.1
    """Both fail: progress gaps up to this are ties (progress is the late dense reward / 10)."""
    hard_factor: float = 2.5
    """A decided pair is hard when its gap is at most ``hard_factor`` times the margin."""

    def __post_init__(self) -> None:
        if self.time_margin < 0 or self.progress_margin < 0 or self.hard_factor < 1:
            raise ValueError(f"invalid preference rule {self}: margins must be >= 0 and hard_factor >= 1")


@dataclass(frozen=True)
class Comparison:
    """The rule's decision on one pair."""

    preference: float
    """1.0 segment_1 better, 0.0 segment_0 better, 0.5 comparable."""
    reason: str
    """``"success"``, ``"speed"``, ``"progress"``, ``"tie_speed"`` or ``"tie_progress"``."""
    hard: bool
    """Decided, but within ``hard_factor`` margins."""
    gap: float
    """The deciding gap: steps of first success (speed) or progress (progress); 0 for success."""

    @property
    def verdict(self) -> int:
        return preference_to_verdict(self.preference)

    @property
    def is_tie(self) -> bool:
        return self.preference == 0.5


def compare_outcomes(a: SegmentOutcome, b: SegmentOutcome, rule: PreferenceRule = PreferenceRule()) -> Comparison:
    """Ground truth for the pair ``(segment_0 = a, segment_1 = b)``."""
    if a.success != b.success:
        return Comparison(1.0 if b.success else 0.0, "success", False, 0.0)
    if a.success:  # both succeed: speed decides
        gap = float(a.first_success - b.first_success)  # > 0: b was faster
        margin = rule.time_margin * max(a.length, b.length)
        if abs(gap) <= margin:
            return Comparison(0.5, "tie_speed", False, gap)
        return Comparison(1.0 if gap > 0 else 0.0, "speed", abs(gap) <= rule.hard_factor * margin, gap)
    gap = b.progress - a.progress  # > 0: b made more progress
    if abs(gap) <= rule.progress_margin:
        return Comparison(0.5, "tie_progress", False, gap)
    return Comparison(1.0 if gap > 0 else 0.0, "progress", abs(gap) <= rule.hard_factor * rule.progress_margin, gap)


def preference_to_verdict(preference: float) -> int:
    """1.0 -> 2 (trajectory 2 better), 0.0 -> 1, 0.5 -> 0 (comparable)."""
    if preference == 1.0:
        return 2
    if preference == 0.0:
        return 1
    if preference == 0.5:
        return 0
    raise ValueError(f"preference must be 0.0, 0.5 or 1.0, got {preference!r}")


def verdict_to_preference(verdict: int) -> float:
    """2 -> 1.0, 1 -> 0.0, 0 -> 0.5."""
    try:
        return {2: 1.0, 1: 0.0, 0: 0.5}[int(verdict)]
    except (KeyError, ValueError, TypeError):
        raise ValueError(f"verdict must be 0, 1 or 2, got {verdict!r}") from None

