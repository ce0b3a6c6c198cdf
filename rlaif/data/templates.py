"""Natural-language templates of the instruction dataset (seed paper §3.1).

A sample's human turn is ``[X_v, X_q, X_i]`` or ``[X_q, X_i, X_v]`` (chosen at
random), its assistant turn ``[X_a, X_e]``:

* ``X_v`` – the video placeholder :data:`VIDEO_TOKEN`;
* ``X_q`` – the question, built around the task's goal from the registry;
* ``X_i`` – the output instruction: how to judge (completion, then speed,
  then progress) and the exact output format;
* ``X_a`` – the chain-of-thought analysis, from god's-eye outcomes;
* ``X_e`` – the verdict line ``Answer: N`` (N = 1, 2, or 0 for comparable).

Each sentence type has several phrasings; the builder draws one per sample and
records which (``template_ids``), so a model cannot learn one string and the
card can report their use.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass

from rlaif.data.outcome import Comparison, SegmentOutcome, ShownFrames
from rlaif.envs.tasks import TaskInfo

__all__ = [
    "VIDEO_TOKEN",
    "ANSWER_PREFIX",
    "QUESTIONS",
    "INSTRUCTIONS",
    "render_question",
    "render_instruction",
    "VERDICT_FIRST_INSTRUCTIONS",
    "render_analysis",
    "ANALYSIS_STYLES",
    "PROGRESS_LEVELS",
    "progress_level",
    "describe_shown",
    "describe_outcome",
    "analysis_parts",
    "render_grounded_analysis",
    "render_evaluation",
    "build_turns",
    "BINARY_INSTRUCTION",
    "binary_prompt",
    "binary_turns",
    "parse_verdict",
    "Claim",
    "parse_claims",
    "claims_verdict",
]

VIDEO_TOKEN = "<video>"
"""Placeholder for the two trajectories' frames in the human turn (spliced by the critic)."""
ANSWER_PREFIX = "Answer:"
"""The verdict line is ``f"{ANSWER_PREFIX} {N}"``."""

QUESTIONS = (
    "This video merges two robot motion trajectory segments. You need to analyze the performance of these two "
    "trajectories and evaluate which one is better. The goal of both trajectories is to {goal}.",
    "The video shows two segments of a robot arm's motion, one after the other. Analyze how well each trajectory "
    "performs and decide which is better. In both, the robot's goal is to {goal}.",
    "Two trajectory segments of a robot manipulator are combined in this video. Judge their performance and tell "
    "which of the two is better. Both trajectories try to {goal}.",
    "Here are two recorded robot trajectories for the same task, shown in one video. The task in both is to {goal}. "
    "Compare the two and evaluate which trajectory performs better.",
)

INSTRUCTIONS = (
    "Judge first whether each trajectory completes the task; if both do, the one that completes it sooner is "
    "better; if neither does, the one that gets closer to completing it is better. Explain your analysis, then end "
    "with a line '" + ANSWER_PREFIX + " N', where N is 1 if trajectory 1 is better, 2 if trajectory 2 is better, "
    "and 0 if they are of comparable quality.",
    "Use these criteria in order: task completion, then speed of completion, then progress toward the goal. "
    "Describe each trajectory, compare them, and finish with '" + ANSWER_PREFIX + " 1', '" + ANSWER_PREFIX
    + " 2' or '" + ANSWER_PREFIX + " 0' (0 means the two are about equally good).",
    "A trajectory that succeeds beats one that fails; between two successes the faster wins; between two failures "
    "the one that ends nearer the goal wins. Give a short analysis and put your verdict on the last line as '"
    + ANSWER_PREFIX + " N' (N = 1, 2, or 0 for comparable quality).",
)

VERDICT_FIRST_INSTRUCTIONS = (
    "Judge first whether each trajectory completes the task; if both do, the one that completes it sooner is "
    "better; if neither does, the one that gets closer to completing it is better. Start with a line '"
    + ANSWER_PREFIX + " N', where N is 1 if trajectory 1 is better, 2 if trajectory 2 is better, and 0 if they are "
    "of comparable quality, then explain your analysis.",
    "Use these criteria in order: task completion, then speed of completion, then progress toward the goal. Open "
    "with '" + ANSWER_PREFIX + " 1', '" + ANSWER_PREFIX + " 2' or '" + ANSWER_PREFIX + " 0' (0 means the two are "
    "about equally good), then describe each trajectory and compare them.",
    "A trajectory that succeeds beats one that fails; between two successes the faster wins; between two failures "
    "the one that ends nearer the goal wins. Put your verdict on the first line as '" + ANSWER_PREFIX
    + " N' (N = 1, 2, or 0 for comparable quality), then give a short analysis.",
)
"""The output instructions of a critique that states its verdict first (``DatasetConfig.verdict_first``)."""

_SUCCESS = (
    "Trajectory {k} completes the task at step {t} of {n}.",
    "In trajectory {k} the robot succeeds after {t} of {n} steps.",
    "Trajectory {k} reaches the goal; success first appears at step {t} of {n}.",
)
_FAILURE = (
    "Trajectory {k} does not complete the task within {n} steps; by its end it has made {progress:.0f}% progress"
    "{distance}, {change}.",
    "In trajectory {k} the robot fails to finish the task in {n} steps, reaching {progress:.0f}% progress"
    "{distance} ({change}).",
    "Trajectory {k} falls short of the goal: after {n} steps its progress is {progress:.0f}%{distance}, {change}.",
)
_DISTANCE = (
    " with the object {dist:.1f} cm from the target",
    ", {dist:.1f} cm short of the target",
)
_GRASP = (
    " The gripper holds the object for {grasp:.0f}% of the steps.",
    " The object is grasped during {grasp:.0f}% of the segment.",
)
_NO_GRASP = (
    " The gripper never holds the object.",
    " No grasp of the object is observed.",
)
_REWARD = (
    " Its average reward is {reward:.2f}.",
    " The mean reward per step is {reward:.2f}.",
)
_COMPARE = {
    "success": (
        "Only trajectory {w} completes the task, so trajectory {w} is better.",
        "Trajectory {w} succeeds while trajectory {l} does not; trajectory {w} is better.",
    ),
    "speed": (
        "Both trajectories complete the task, but trajectory {w} does so {gap} steps earlier, so it is better.",
        "Both succeed; trajectory {w} is faster by {gap} steps and is therefore better.",
    ),
    "progress": (
        "Neither trajectory completes the task, but trajectory {w} gets closer to the goal, so it is better.",
        "Both fail; trajectory {w} makes more progress toward the goal and is the better one.",
    ),
    "tie_speed": (
        "Both trajectories complete the task at nearly the same time, so they are of comparable quality.",
        "Both succeed within {gap} steps of each other; neither is clearly better.",
    ),
    "tie_progress": (
        "Neither trajectory completes the task and both get about equally close to the goal, so they are comparable.",
        "Both fail with similar progress toward the goal; neither is clearly better.",
    ),
}
_EVALUATION = (
    "{answer_prefix} {n}",
)


def _pick(rng: random.Random, options: tuple[str, ...], name: str, ids: dict[str, int]) -> str:
    i = rng.randrange(len(options))
    ids[name] = i
    return options[i]


def render_question(goal: str, rng: random.Random, ids: dict[str, int]) -> str:
    return _pick(rng, QUESTIONS, "question", ids).format(goal=goal)


def render_instruction(rng: random.Random, ids: dict[str, int], verdict_first: bool = False) -> str:
    return _pick(rng, VERDICT_FIRST_INSTRUCTIONS if verdict_first else INSTRUCTIONS, "instruction", ids)


def _change_phrase(o: SegmentOutcome) -> str:
    if o.improvement > 0.05:
        return f"up {100 * o.improvement:.0f} points from its start"
    if o.improvement < -0.05:
        return f"down {-100 * o.improvement:.0f} points from its start"
    return "about the same as at its start"


def describe_outcome(k: int, o: SegmentOutcome, task: TaskInfo, rng: random.Random, ids: dict[str, int]) -> str:
    """The ``simulator``-style sentence for trajectory ``k`` (steps, progress, distance, grasp, mean reward)."""
    if o.success:
        text = _pick(rng, _SUCCESS, f"success_{k}", ids).format(k=k, t=o.first_success, n=o.length)
    else:
        distance = ""
        if task.has_distance:
            distance = _pick(rng, _DISTANCE, f"distance_{k}", ids).format(dist=100 * o.final_distance)
        text = _pick(rng, _FAILURE, f"failure_{k}", ids).format(
            k=k, n=o.length, progress=100 * o.progress, distance=distance, change=_change_phrase(o)
        )
    if task.grasps:  # only where Meta-World's grasp_success means holding an object
        if o.grasp_fraction > 0:
            text += _pick(rng, _GRASP, f"grasp_{k}", ids).format(grasp=100 * o.grasp_fraction)
        else:
            text += _pick(rng, _NO_GRASP, f"grasp_{k}", ids)
    text += _pick(rng, _REWARD, f"reward_{k}", ids).format(reward=o.mean_reward)
    return text


def render_analysis(o1: SegmentOutcome, o2: SegmentOutcome, cmp: Comparison, rng: random.Random,
                    ids: dict[str, int], *, task: TaskInfo) -> str:
    """X_a in the ``simulator`` style for (trajectory 1 = segment_0 with ``o1``, trajectory 2 = segment_1 with ``o2``)."""
    return " ".join(analysis_parts("simulator", (o1, o2), cmp, rng, ids, task=task))


# ------------------------------------------------------ frame-grounded analysis
ANALYSIS_STYLES = ("grounded", "simulator")
"""``grounded``: only what the shown frames can show (completed or not, from which shown frame, a coarse
progress level); ``simulator``: the god's-eye figures (steps, centimetres, grasp time, mean reward)."""

PROGRESS_LEVELS = ((0.25, "little"), (0.5, "some"), (0.75, "good"), (float("inf"), "high"))
"""Upper bounds of the rule's progress (late dense reward / 10) for each coarse level."""

_G_SUCCESS = (
    "Trajectory {k} completes the task; it is done from frame {j} of {n}.",
    "In trajectory {k} the robot succeeds, from frame {j} of {n} on.",
)
_G_FAILURE = (
    "Trajectory {k} does not complete the task; it ends with {level} progress.",
    "In trajectory {k} the robot does not succeed and ends with {level} progress.",
)
_G_COMPARE = {
    "success": (
        "Only trajectory {w} completes the task, so trajectory {w} is better.",
        "Trajectory {w} succeeds and trajectory {l} does not, so trajectory {w} is better.",
    ),
    "speed": (
        "Both complete the task, but trajectory {w} is done earlier, so trajectory {w} is better.",
        "Both succeed; trajectory {w} is faster, so trajectory {w} is better.",
    ),
    "progress": (
        "Neither completes the task, but trajectory {w} ends with more progress, so trajectory {w} is better.",
        "Both fail; trajectory {w} gets closer to the goal, so trajectory {w} is better.",
    ),
    "tie_speed": (
        "Both complete the task at about the same time, so they are comparable.",
        "Both succeed and neither is clearly faster, so they are comparable.",
    ),
    "tie_progress": (
        "Neither completes the task and both end with similar progress, so they are comparable.",
        "Both fail with about the same progress, so they are comparable.",
    ),
}


def progress_level(progress: float) -> str:
    """The coarse word for a progress in [0, 1] (see :data:`PROGRESS_LEVELS`)."""
    return next(word for bound, word in PROGRESS_LEVELS if progress < bound)


def describe_shown(k: int, shown: ShownFrames, o: SegmentOutcome, rng: random.Random, ids: dict[str, int]) -> str:
    """The grounded sentence for trajectory ``k``: completed or not, from which shown frame, or its progress level.

    Success follows the rule (``o.success``); its frame is the first shown
    frame with success, else (a success between two shown frames that did not
    last) the first shown frame after it.
    """
    n = len(shown.steps)
    if o.success:
        j = shown.first_success_frame
        if j < 0:
            j = next((i + 1 for i, t in enumerate(shown.steps) if t >= o.first_success), n)
        return _pick(rng, _G_SUCCESS, f"success_{k}", ids).format(k=k, j=j, n=n)
    return _pick(rng, _G_FAILURE, f"failure_{k}", ids).format(k=k, level=progress_level(o.progress))


def render_grounded_analysis(s1: ShownFrames, s2: ShownFrames, o1: SegmentOutcome, o2: SegmentOutcome,
                             cmp: Comparison, rng: random.Random, ids: dict[str, int]) -> str:
    """X_a in the ``grounded`` style: one sentence per trajectory, then the comparison (the verdict line follows)."""
    return " ".join(analysis_parts("grounded", (o1, o2), cmp, rng, ids, shown=(s1, s2)))


def analysis_parts(style: str, outcomes: tuple[SegmentOutcome, SegmentOutcome], cmp: Comparison,
                   rng: random.Random, ids: dict[str, int], *, task: TaskInfo | None = None,
                   shown: tuple[ShownFrames, ShownFrames] | None = None) -> tuple[str, str, str]:
    """The analysis's three parts: trajectory 1's sentence, trajectory 2's, and the comparison.

    ``style`` is one of :data:`ANALYSIS_STYLES`; ``grounded`` needs ``shown``, ``simulator`` needs ``task``.
    """
    winner = cmp.verdict  # 1, 2, or 0 for a tie
    loser = {2: 1, 1: 2}.get(winner, 0)
    if style == "grounded":
        if shown is None:
            raise ValueError("the grounded analysis needs the shown frames' facts (shown=...)")
        d1, d2 = (describe_shown(k + 1, shown[k], outcomes[k], rng, ids) for k in (0, 1))
        comparison = _pick(rng, _G_COMPARE[cmp.reason], "compare", ids).format(w=winner, l=loser)
        return d1, d2, comparison
    if style == "simulator":
        if task is None:
            raise ValueError("the simulator analysis needs the task (task=...)")
        comparison = _pick(rng, _COMPARE[cmp.reason], "compare", ids).format(
            w=winner, l=loser, gap=int(round(abs(cmp.gap))))
        return describe_outcome(1, outcomes[0], task, rng, ids), describe_outcome(2, outcomes[1], task, rng, ids), \
            comparison
    raise ValueError(f"analysis style must be one of {ANALYSIS_STYLES}, got {style!r}")


def render_evaluation(cmp: Comparison, rng: random.Random, ids: dict[str, int]) -> str:
    """X_e: the verdict line."""
    return _pick(rng, _EVALUATION, "evaluation", ids).format(answer_prefix=ANSWER_PREFIX, n=cmp.verdict)


def build_turns(question: str, instruction: str, analysis: str, evaluation: str, video_first: bool,
                verdict_first: bool = False) -> list[dict[str, str]]:
    """The LLaVA conversation: human ``[X_v, X_q, X_i]`` or ``[X_q, X_i, X_v]``, gpt ``[X_a, X_e]`` (the
    paper's chain of thought), or ``[X_e, X_a]`` with ``verdict_first`` (the verdict, then the analysis behind
    it: a free reading that cannot follow claims the frames do not ground, docs/experiments/critic.md E63)."""
    if video_first:
        human = f"{VIDEO_TOKEN}\n{question}\n{instruction}"
    else:
        human = f"{question}\n{instruction}\n{VIDEO_TOKEN}"
    reply = f"{evaluation}\n{analysis}" if verdict_first else f"{analysis}\n{evaluation}"
    return [{"from": "human", "value": human}, {"from": "gpt", "value": reply}]


BINARY_INSTRUCTION = (
    "A trajectory that succeeds beats one that fails; between two successes the faster wins; between two failures "
    "the one that ends nearer the goal wins. Which trajectory is better? Reply with the verdict alone: '"
    + ANSWER_PREFIX + " 1' or '" + ANSWER_PREFIX + " 2'."
)
"""The binary judgement of Table 1's protocol ("prompting the model to provide binary judgments"): the verdict
alone, no analysis, no "0"."""


def binary_prompt(question: str, video_first: bool) -> str:
    """The human turn of a binary judgement: the sample's question with :data:`BINARY_INSTRUCTION`."""
    return build_turns(question, BINARY_INSTRUCTION, "", "", video_first)[0]["value"]


def binary_turns(question: str, verdict: int, video_first: bool) -> list[dict[str, str]]:
    """The conversation of a binary judgement: :func:`binary_prompt`, and the verdict line alone (``verdict`` 1
    or 2; a tie has no binary answer)."""
    if verdict not in (1, 2):
        raise ValueError(f"a binary judgement needs verdict 1 or 2, got {verdict!r} (ties have no binary answer)")
    return [{"from": "human", "value": binary_prompt(question, video_first)},
            {"from": "gpt", "value": f"{ANSWER_PREFIX} {verdict}"}]


_ANSWER_RE = re.compile(r"answer[\s*_]*(?:is)?[\s*_]*[:=\-]?[\s*_\"'`(\[]*([012])(?![0-9])", re.IGNORECASE)
_BETTER_RE = re.compile(r"trajectory\s*([12])\s+is\s+(?:clearly\s+|therefore\s+)?(?:the\s+)?better", re.IGNORECASE)


def parse_verdict(text: str | None) -> int | None:
    """The verdict (1, 2, or 0 for comparable) in a critic's reply, or ``None`` (abstain).

    Reads the last ``Answer: N`` (any case and spacing, optional markdown or
    quotes around N, trailing text allowed); failing that, the last
    "trajectory N is better". Anything else is an abstention, never a guess.
    """
    if not isinstance(text, str):
        return None
    found = _ANSWER_RE.findall(text)
    if found:
        return int(found[-1])
    found = _BETTER_RE.findall(text)
    return int(found[-1]) if found else None


@dataclass(frozen=True)
class Claim:
    """What a ``grounded`` analysis says of one trajectory: ``success``, the shown ``frame`` (1-based) it is
    done from, and its progress ``level`` (a word of :data:`PROGRESS_LEVELS`) where it fails."""

    success: bool
    frame: int | None = None
    level: str | None = None


_LEVELS = "|".join(word for _, word in PROGRESS_LEVELS)
_CLAIM_SUCCESS_RE = re.compile(
    r"trajectory (\d) completes the task; it is done from frame (\d+)|"
    r"in trajectory (\d) the robot succeeds, from frame (\d+)", re.IGNORECASE)
_CLAIM_FAILURE_RE = re.compile(
    rf"trajectory (\d) does not complete the task; it ends with ({_LEVELS}) progress|"
    rf"in trajectory (\d) the robot does not succeed and ends with ({_LEVELS}) progress", re.IGNORECASE)


def parse_claims(text: str | None) -> dict[int, Claim]:
    """``{trajectory: Claim}`` for each trajectory (1, 2) that a ``grounded`` analysis (:func:`describe_shown`'s
    sentences) describes; the first sentence about a trajectory counts. A trajectory with no such sentence is
    absent (the critic did not say)."""
    found: list[tuple[int, int, Claim]] = []
    for m in _CLAIM_SUCCESS_RE.finditer(text or ""):
        k, j = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        found.append((m.start(), int(k), Claim(True, frame=int(j))))
    for m in _CLAIM_FAILURE_RE.finditer(text or ""):
        k, word = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        found.append((m.start(), int(k), Claim(False, level=word.lower())))
    out: dict[int, Claim] = {}
    for _, k, claim in sorted(found, key=lambda f: f[0]):
        if k in (1, 2):
            out.setdefault(k, claim)
    return out


def claims_verdict(claims: dict[int, Claim]) -> int | None:
    """The verdict that two claims imply under the rule as the grounded analysis states it (success, then the
    earlier shown frame, then the higher progress level; 0 where the claims do not separate the two), or
    ``None`` when a trajectory has no claim."""
    if 1 not in claims or 2 not in claims:
        return None
    a, b = claims[1], claims[2]
    if a.success != b.success:
        return 1 if a.success else 2
    if a.success:
        if a.frame is None or b.frame is None or a.frame == b.frame:
            return 0
        return 1 if a.frame < b.frame else 2
    order = [word for _, word in PROGRESS_LEVELS]
    la, lb = order.index(a.level), order.index(b.level)
    return 0 if la == lb else (1 if la > lb else 2)
