import random

import pytest
import torch
from tensordict import TensorDict

from rlaif.data import (
    PreferenceRule,
    SegmentOutcome,
    compare_outcomes,
    preference_to_verdict,
    segment_outcome,
    verdict_to_preference,
)
from rlaif.data.templates import ANSWER_PREFIX, VIDEO_TOKEN, build_turns, render_analysis, render_evaluation
from rlaif.envs import get_task


def _steps(success_at=None, reward=1.0, n=100):
    success = torch.zeros(n, 1, dtype=torch.bool)
    if success_at is not None:
        success[success_at - 1:] = True
    info = {k: torch.zeros(n, 1) for k in ("obj_to_target", "grasp_success", "near_object")}
    info["obj_to_target"][:] = 0.2
    nxt = TensorDict({"success": success, "env_reward": torch.full((n, 1), float(reward)), "info": dict(info)}, [n])
    return TensorDict({"info": dict(info), "next": nxt}, [n])


def _o(success, first=-1, progress=0.0, length=100):
    return SegmentOutcome(length, success, first, progress, 0.0, 0.1, 0.0, 0.0, 1.0)


def test_segment_outcome():
    steps = _steps(success_at=30, reward=5.0)
    o = segment_outcome(steps)
    assert o.success and o.first_success == 30 and o.length == 100
    assert o.progress == pytest.approx(0.5)
    late = segment_outcome(steps, 40, 90)  # success already holds at the window's start
    assert late.first_success == 1 and late.length == 50
    early = segment_outcome(steps, 0, 20)
    assert not early.success and early.first_success == -1
    with pytest.raises(ValueError, match="outside"):
        segment_outcome(steps, 50, 200)


def test_rule_success_beats_failure_both_orders():
    assert compare_outcomes(_o(True, 90), _o(False, progress=0.9)).preference == 0.0
    assert compare_outcomes(_o(False, progress=0.9), _o(True, 90)).preference == 1.0
    assert compare_outcomes(_o(True, 90), _o(False)).reason == "success"


def test_rule_speed_and_tie():
    rule = PreferenceRule(time_margin=0.1, hard_factor=2.5)  # margin 10 steps of 100, hard up to 25
    fast_wins = compare_outcomes(_o(True, 60), _o(True, 20), rule)
    assert fast_wins.preference == 1.0 and fast_wins.reason == "speed" and not fast_wins.hard
    hard = compare_outcomes(_o(True, 20), _o(True, 40), rule)
    assert hard.preference == 0.0 and hard.hard
    tie = compare_outcomes(_o(True, 20), _o(True, 28), rule)
    assert tie.preference == 0.5 and tie.reason == "tie_speed" and tie.is_tie and tie.verdict == 0


def test_rule_progress_and_tie():
    rule = PreferenceRule(progress_margin=0.1, hard_factor=2.0)
    assert compare_outcomes(_o(False, progress=0.2), _o(False, progress=0.8), rule).preference == 1.0
    close = compare_outcomes(_o(False, progress=0.5), _o(False, progress=0.35), rule)
    assert close.preference == 0.0 and close.hard
    tie = compare_outcomes(_o(False, progress=0.5), _o(False, progress=0.45), rule)
    assert tie.preference == 0.5 and tie.reason == "tie_progress"
    with pytest.raises(ValueError):
        PreferenceRule(hard_factor=0.5)


def test_verdict_mapping():
    for pref, verdict in ((1.0, 2), (0.0, 1), (0.5, 0)):
        assert preference_to_verdict(pref) == verdict and verdict_to_preference(verdict) == pref
    with pytest.raises(ValueError):
        preference_to_verdict(0.3)
    with pytest.raises(ValueError):
        verdict_to_preference(3)


def test_turn_orders_and_answer_line():
    first = build_turns("Q", "I", "A", "Answer: 1", video_first=True)
    last = build_turns("Q", "I", "A", "Answer: 1", video_first=False)
    assert first[0]["value"].startswith(VIDEO_TOKEN) and last[0]["value"].endswith(VIDEO_TOKEN)
    assert [t["from"] for t in first] == ["human", "gpt"]
    assert first[1]["value"] == "A\nAnswer: 1"
    cmp = compare_outcomes(_o(True, 10), _o(False))
    assert render_evaluation(cmp, random.Random(0), {}) == f"{ANSWER_PREFIX} 1"


def test_analysis_templates_vary_and_follow_the_task():
    cmp = compare_outcomes(_o(True, 10), _o(False, progress=0.3))
    texts = {render_analysis(_o(True, 10), _o(False, progress=0.3), cmp, random.Random(s), {},
                             task=get_task("pick-place")) for s in range(30)}
    assert len(texts) > 5  # several phrasings per sentence type
    assert all("10 of 100" in t for t in texts)
    assert any("grasp" in t or "holds the object" in t for t in texts)
    # button tasks report no grasping: Meta-World's grasp_success there only means "gripper open"
    button = render_analysis(_o(True, 10), _o(False), cmp, random.Random(0), {}, task=get_task("button-press"))
    assert "grasp" not in button and "holds" not in button


# ------------------------------------------------ shown frames, frame oracle, grounded text
from rlaif.data.outcome import ShownFrames, frame_oracle, shown_frames  # noqa: E402
from rlaif.data.templates import progress_level, render_grounded_analysis  # noqa: E402


def _shown(success, progress):
    return ShownFrames(tuple(range(0, 10 * len(success), 10)), tuple(success), tuple(progress))


def test_shown_frames_read_the_steps_behind_each_frame():
    steps = _steps(success_at=35, reward=4.0)
    shown = shown_frames(steps, 20, [20, 30, 40, 50])
    assert shown.steps == (0, 10, 20, 30)
    # frame at absolute step 40 covers steps (30, 40]: success at 35 shows there first
    assert shown.success == (False, False, True, True) and shown.first_success_frame == 3
    assert shown.progress == pytest.approx((0.4,) * 4)
    reset = shown_frames(steps, 0, [0, 10])
    assert reset.success == (False, False) and reset.steps == (0, 10)


def test_instant_shown_frames_see_only_the_shown_states():
    steps = _steps(reward=4.0)
    steps["next", "success"][34:37] = True  # a transient success: the states after steps 35-37
    since = shown_frames(steps, 20, [20, 30, 40, 50])
    instant = shown_frames(steps, 20, [20, 30, 40, 50], instant=True)
    assert since.success == (False, False, True, False)  # the frame at 40 covers (30, 40]
    assert instant.success == (False, False, False, False)  # no shown state succeeds
    assert frame_oracle(since, _shown([False] * 4, [0.4] * 4)) == 0.0
    assert frame_oracle(instant, _shown([False] * 4, [0.4] * 4)) == 0.5  # same progress: a tie
    assert shown_frames(steps, 20, [20, 36, 50], instant=True).success == (False, True, False)
    assert instant.progress == since.progress and instant.steps == since.steps


def test_frame_oracle_follows_the_rule_on_the_shown_frames_only():
    win, lose = _shown([False, True, True], [0.2, 1, 1]), _shown([False, False, False], [0.1, 0.2, 0.3])
    assert frame_oracle(win, lose) == 0.0 and frame_oracle(lose, win) == 1.0  # success beats failure
    late = _shown([False, False, True], [0.1, 0.2, 1])
    assert frame_oracle(late, win) == 1.0 and frame_oracle(win, win) == 0.5  # earlier frame wins; same frame ties
    near = _shown([False] * 3, [0.1, 0.2, 0.35])
    assert frame_oracle(lose, near) == 0.5  # last-frame progress gap 0.05 <= margin 0.1
    assert frame_oracle(lose, _shown([False] * 3, [0.1, 0.2, 0.6])) == 1.0
    assert ShownFrames.from_dict(win.to_dict()) == win


def test_grounded_analysis_states_only_what_frames_show():
    s1, s2 = _shown([False, True, True], [0.2, 1, 1]), _shown([False] * 3, [0.1, 0.3, 0.6])
    o1, o2 = _o(True, 15, 1.0), _o(False, progress=0.6)
    cmp = compare_outcomes(o1, o2)
    texts = {render_grounded_analysis(s1, s2, o1, o2, cmp, random.Random(seed), {}) for seed in range(20)}
    assert len(texts) > 1  # phrasings vary
    for t in texts:
        assert "frame 2 of 3" in t and "good progress" in t and "trajectory 1 is better" in t
        assert "step" not in t and "cm" not in t and "%" not in t  # no figures the frames cannot show
    assert [progress_level(p) for p in (0.0, 0.3, 0.6, 0.9)] == ["little", "some", "good", "high"]


def test_unknown_analysis_style_is_refused():
    from rlaif.data import DatasetConfig

    with pytest.raises(ValueError, match="analysis_style"):
        DatasetConfig(analysis_style="verbose")


def test_claims_parse_back_from_every_grounded_phrasing():
    from rlaif.data.templates import Claim, claims_verdict, parse_claims

    s1, s2 = _shown([False, True, True], [0.2, 1, 1]), _shown([False] * 3, [0.1, 0.3, 0.6])
    both = _shown([False, False, True], [0.1, 0.2, 1])
    cases = [((s1, _o(True, 15, 1.0)), (s2, _o(False, progress=0.6)), 1),
             ((s2, _o(False, progress=0.6)), (s1, _o(True, 15, 1.0)), 2),
             ((both, _o(True, 30, 1.0)), (s1, _o(True, 15, 1.0)), 2)]
    for (a, oa), (b, ob), verdict in cases:
        cmp = compare_outcomes(oa, ob)
        for seed in range(20):  # every phrasing of each sentence
            claims = parse_claims(render_grounded_analysis(a, b, oa, ob, cmp, random.Random(seed), {}))
            assert set(claims) == {1, 2} and claims_verdict(claims) == verdict
    claims = parse_claims(render_grounded_analysis(s1, s2, _o(True, 15, 1.0), _o(False, progress=0.6),
                                                   compare_outcomes(_o(True, 15, 1.0), _o(False, progress=0.6)),
                                                   random.Random(0), {}))
    assert claims == {1: Claim(True, frame=2), 2: Claim(False, level="good")}
    assert parse_claims("Trajectory 2 is better.") == {} and parse_claims(None) == {}
    assert claims_verdict({1: Claim(True, frame=2)}) is None  # one trajectory undescribed
    assert claims_verdict({1: Claim(False, level="some"), 2: Claim(False, level="some")}) == 0


def test_generation_scores_split_free_generation_errors():
    from types import SimpleNamespace

    from rlaif.critic.diagnostics import generation_scores

    win = "Trajectory 1 completes the task; it is done from frame 2 of 8."
    fail = "In trajectory 2 the robot does not succeed and ends with some progress."
    truth_text = f"{win} {fail} Only trajectory 1 completes the task, so trajectory 1 is better."
    entries = [{"verdict": 1, "analysis": truth_text} for _ in range(4)] + [{"verdict": 0, "analysis": ""}]
    swapped = ("Trajectory 1 does not complete the task; it ends with little progress. "
               "Trajectory 2 completes the task; it is done from frame 3 of 8.")
    records = [
        {"index": 0, "truth": 1, "verdict": 1, "binary_verdict": 1, "reply": f"{truth_text}\nAnswer: 1"},  # right
        {"index": 1, "truth": 1, "verdict": 2, "binary_verdict": 2, "reply": f"{swapped}\nAnswer: 2"},  # wrong claims
        {"index": 2, "truth": 1, "verdict": 2, "binary_verdict": 1, "reply": f"{truth_text}\nAnswer: 2"},  # ignores them
        {"index": 3, "truth": 1, "verdict": 0, "binary_verdict": 1,
         "reply": "Trajectory 1 does not complete the task; it ends with some progress. " + fail + "\nAnswer: 0"},
        {"index": 4, "truth": 0, "verdict": 0, "reply": "Answer: 0"},  # a true tie: not scored
    ]
    g = generation_scores(SimpleNamespace(entries=entries), records)
    assert g["pairs"] == 4 and g["said_tie"] == 0.25 and g["abstained"] == 0.0
    assert g["accuracy"]["correct"] == 1 and g["committed"]["pairs"] == 3 and g["committed"]["correct"] == 1
    assert g["says_1"] == pytest.approx(1 / 3) and g["truth_1"] == 1.0
    assert g["claims_true"] == pytest.approx(5 / 8) and g["both_claims_true"] == 0.5
    assert g["follows_claims"] == 0.75  # all but record 2 state the verdict their claims imply
    assert g["accuracy_claims_true"]["pairs"] == 2 and g["accuracy_claims_true"]["correct"] == 1
    assert g["accuracy_claims_wrong"]["correct"] == 0 and g["tie_from_claims"] == 1.0
    assert g["binary_agrees"] == pytest.approx(2 / 3)
    assert generation_scores(SimpleNamespace(entries=entries), records[4:]) == {"pairs": 0}
    simulator = [{**e, "analysis": "Trajectory 1 completes the task at step 40 of 250."} for e in entries]
    g = generation_scores(SimpleNamespace(entries=simulator), records)
    assert "follows_claims" not in g and "claims_true" not in g and g["said_tie"] == 0.25  # no grounded claims
