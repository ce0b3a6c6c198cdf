"""`rlaif STAGE --preset P` (default cpu) starts from what `rlaif pipeline --preset P` gives that stage."""

import dataclasses
import importlib
import json

import pytest

from rlaif_recipes._config import parse_config
from rlaif_recipes.pipeline import _BY_NAME, _OWNED, PRESETS, PipelineConfig, stage_configs

STAGE_COMMANDS = ("dataset", "finetune", "evaluate-critic", "train-reward", "compare-rewards")


def _pipeline(preset, run_dir, tmp_path):
    return PipelineConfig(preset=preset, out=str(run_dir), **({"llava_dir": str(tmp_path)} if preset == "paper" else {}))


def _parsed(command, preset, *argv, tmp_path):
    """The command's config from its command line, as `rlaif COMMAND` parses it (rlaif_recipes.cli.main)."""
    need = {("finetune", "paper"): ["--llava-dir", str(tmp_path)],  # the paper's critic is LLaVA
            ("compare-rewards", "cpu"): ["--critic-run", str(tmp_path / "critic")]}  # its critic-online row
    module = importlib.import_module(_BY_NAME[command].module if command in _BY_NAME else "rlaif_recipes.train_policy")
    return parse_config(module.CONFIG, ["--preset", preset, *need.get((command, preset), []), *argv])


@pytest.mark.parametrize("preset", list(PRESETS))
@pytest.mark.parametrize("command", STAGE_COMMANDS)
def test_a_stage_commands_defaults_are_its_pipeline_stage(tmp_path, command, preset):
    run_dir = tmp_path / "run"
    [built, *_] = stage_configs(_pipeline(preset, run_dir, tmp_path), run_dir, _BY_NAME[command])
    parsed = _parsed(command, preset, tmp_path=tmp_path)
    where = _OWNED[command] - {"tasks", "seeds"}  # paths the pipeline sets itself; compare-rewards' tasks, seeds are the preset's
    differ = {f.name: (getattr(parsed, f.name), getattr(built, f.name)) for f in dataclasses.fields(built)
              if f.name not in where and getattr(parsed, f.name) != getattr(built, f.name)}
    assert not differ, f"`rlaif {command} --preset {preset}` (command line, pipeline): {differ}"


def test_finetune_defaults_to_the_cpu_pipelines_critic_and_flags_still_win(tmp_path):
    from rlaif_recipes.finetune import FinetuneConfig

    c = parse_config(FinetuneConfig, [])
    assert (c.binary_share, c.vision_weighting, c.vision_centre, c.vision_steps, c.epochs, c.tokens_per_frame) == (
        1.0, "positions", True, 500, 4.0, 1)
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"vision_steps": 9, "binary_share": 0.5}))
    c = parse_config(FinetuneConfig, ["--config", str(path), "--binary-share", "0", "--no-vision-centre",
                                      "--vision-weighting", "rule"])
    assert (c.binary_share, c.vision_weighting, c.vision_centre, c.vision_steps, c.epochs) == (
        0.0, "rule", False, 9, 4.0)  # flags over the file over the preset
    smoke = parse_config(FinetuneConfig, ["--preset", "smoke"])
    assert (smoke.vision_steps, smoke.lm_dim, smoke.epochs) == (3, 32, 1.0)
    assert FinetuneConfig().binary_share == 0.0  # in Python the dataclass is unchanged: the preset is the CLI's


def test_the_help_states_the_presets_defaults(capsys):
    from rlaif_recipes.finetune import FinetuneConfig

    with pytest.raises(SystemExit):
        parse_config(FinetuneConfig, ["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--preset {cpu,paper,smoke}" in text
    assert "(default: 500; --preset smoke: 3)" in text and "(default: compact; --preset paper: llava)" in text


@pytest.mark.parametrize("preset", list(PRESETS))
def test_train_policy_defaults_are_the_pipelines_policy_runs(tmp_path, monkeypatch, preset):
    """Every setting the compare-rewards stage gives a policy run, but for which run it is, is train-policy's
    default under the same preset."""
    from rlaif_recipes import compare_rewards

    run_dir = tmp_path / "run"
    [cmp] = stage_configs(_pipeline(preset, run_dir, tmp_path), run_dir, _BY_NAME["compare-rewards"])
    cmp.progress = False
    (run_dir / "critic").mkdir(parents=True)  # what compare-rewards checks before it plans its runs
    (run_dir / "critic" / "critic.json").write_text("{}")
    for task in cmp.tasks:
        for sub, name in (("reward_model", "model.json"), ("liv", "liv.json")):
            (run_dir / "reward" / task / sub).mkdir(parents=True)
            (run_dir / "reward" / task / sub / name).write_text("{}")
    runs = []

    class Planned(Exception):
        pass

    def planned(config, pending):
        raise Planned

    monkeypatch.setattr(compare_rewards, "TrainPolicyConfig", lambda **kw: runs.append(kw) or kw)
    monkeypatch.setattr(compare_rewards, "_train_pending", planned)
    with pytest.raises(Planned):
        compare_rewards.run(cmp)
    assert len(runs) == len(cmp.tasks) * len(cmp.seeds) * len(cmp.rewards)
    parsed = _parsed("train-policy", preset, "--reward", "env", tmp_path=tmp_path)
    which = {"out", "task", "seed", "reward", "reward_model", "liv", "teacher", "critic_run", "camera", "progress",
             "threads"}
    # fields the config records as their effective value (what a run of another reward makes of them) are
    # compared with the command's default itself
    from rlaif_recipes.pipeline import command_defaults

    defaults = command_defaults(preset, "train-policy")
    effective = {"teacher_render", "feedback_window"}

    def default(k):
        return defaults.get(k, getattr(parsed, k)) if k in effective else getattr(parsed, k)

    differ = {(kw["reward"], k): (default(k), v) for kw in runs for k, v in kw.items()
              if k not in which and default(k) != v}
    assert not differ, f"`rlaif train-policy --preset {preset}` (command line, pipeline run): {differ}"
    from rlaif_recipes.pipeline import _POLICY_FIELDS

    unmapped = {k for kw in runs for k in kw if k not in which and k not in _POLICY_FIELDS.values()}
    assert not unmapped, f"compare-rewards passes {sorted(unmapped)} to its runs: add them to pipeline._POLICY_FIELDS"
