"""`rlaif evaluate-tasks` refuses the critic's training tasks at once, and defaults to tasks no default critic saw.

The scoring itself runs end to end in tests/test_finetune.py (it needs a fine-tuned critic)."""

import json
import subprocess
import sys
import time

from conftest import cli_refusal

from rlaif.envs import TRAIN_TASKS
from rlaif.envs.tasks import task_split
from rlaif_recipes.evaluate_tasks import EvaluateTasksConfig


def _critic_run(tmp_path, train_tasks=TRAIN_TASKS):
    """The files evaluate-tasks reads before any work: a final checkpoint, critic.json, config.json and the
    manifest of the critic's dataset."""
    run, dataset = tmp_path / "critic", tmp_path / "dataset"
    (run / "checkpoints" / "frac_1").mkdir(parents=True)
    (run / "checkpoints" / "frac_1" / "trainable.safetensors").write_bytes(b"")
    (run / "critic.json").write_text("{}")
    (run / "config.json").write_text(json.dumps({"dataset": str(dataset)}))
    dataset.mkdir()
    (dataset / "dataset.json").write_text(json.dumps({"config": {"train_tasks": list(train_tasks)}}))
    return run


def test_default_tasks_are_outside_both_splits():
    assert {task_split(t) for t in EvaluateTasksConfig().tasks} == {"other"}


def test_a_training_task_is_refused_in_one_line_before_any_work(tmp_path, capsys):
    run, out = _critic_run(tmp_path), tmp_path / "out"
    code, err = cli_refusal(capsys, "evaluate-tasks", "--critic-run", str(run), "--tasks", "door-lock,window-close",
                            "--out", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "window-close: in the training split of this critic's dataset (16 tasks:" in err
    assert "e.g. door-lock, door-unlock" in err and not out.exists()
    # once through a real process: exit status 2, no traceback, seconds
    start = time.time()
    proc = subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", "evaluate-tasks", "--critic-run", str(run),
                           "--tasks", "window-close", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "training split" in proc.stderr, proc.stderr
    assert time.time() - start < 60 and not out.exists()


def test_the_refusal_follows_the_critics_own_training_split(tmp_path, capsys):
    """A critic trained on other tasks than the registry's split: its own training tasks are refused, a registry
    training task it never saw is not."""
    run = _critic_run(tmp_path, train_tasks=("plate-slide-side",))
    code, err = cli_refusal(capsys, "evaluate-tasks", "--critic-run", str(run), "--tasks", "plate-slide-side",
                            "--out", str(tmp_path / "out"))
    assert code == 2 and "plate-slide-side: in the training split" in err
    from rlaif_recipes.evaluate_tasks import check_unseen

    assert check_unseen(("button-press",), run)["config"]["train_tasks"] == ["plate-slide-side"]
    missing = tmp_path / "nowhere"
    code, err = cli_refusal(capsys, "evaluate-tasks", "--critic-run", str(missing), "--out", str(tmp_path / "o2"))
    assert code == 2 and "has no final checkpoint" in err


def test_a_training_task_is_refused_before_the_critic_run_is_even_looked_for(tmp_path, capsys):
    """With no critic run (a fresh checkout), the paper's training split decides, named in the one-line error."""
    code, err = cli_refusal(capsys, "evaluate-tasks", "--critic-run", str(tmp_path / "none"), "--tasks", "window-close",
                            "--out", str(tmp_path / "out"))
    assert code == 2 and "window-close: in the training split (16 tasks:" in err and "door-lock" in err, err
    code, err = cli_refusal(capsys, "evaluate-tasks", "--critic-run", str(tmp_path / "none"), "--tasks", "door-lock",
                            "--out", str(tmp_path / "out"))
    assert code == 2 and "has no final checkpoint" in err, err  # an unseen task: then the missing run is named
