"""Recipe configs as command lines: types, optional booleans, config files, errors."""

import json
from dataclasses import dataclass
from typing import Optional

import pytest

from rlaif_recipes._config import InputError, cfg, parse_config, start_run


@dataclass
class _Config:
    """A test config."""

    name: str = cfg("x", "a string")
    steps: int = cfg(3, "an int")
    tasks: tuple[str, ...] = cfg(("a", "b"), "a tuple")
    flag: bool = cfg(True, "a bool")
    maybe: Optional[bool] = cfg(None, "unset means automatic")
    limit: Optional[int] = cfg(5, "an optional int")


def test_flags_override_file_and_defaults(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"steps": 7, "tasks": ["q"]}))
    c = parse_config(_Config, ["--config", str(path), "--name", "y", "--no-flag", "--limit", "none"])
    assert (c.name, c.steps, c.tasks, c.flag, c.maybe, c.limit) == ("y", 7, ("q",), False, None, None)
    assert parse_config(_Config, ["--tasks", "r, s", "--steps", "2"]).tasks == ("r", "s")


def test_optional_bool_is_a_switch_not_a_string():
    assert parse_config(_Config, ["--no-maybe"]).maybe is False  # bool("false") would be True
    assert parse_config(_Config, ["--maybe"]).maybe is True
    assert parse_config(_Config, []).maybe is None


def test_unknown_file_fields_are_refused(tmp_path, capsys):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"stepz": 1}))
    with pytest.raises(SystemExit):
        parse_config(_Config, ["--config", str(path)])
    assert "unknown fields" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["finetune", "--dataset", "{tmp}/none"], "--dataset {tmp}/none: no dataset.json there"),
    (["evaluate-critic", "--runs", "{tmp}/none", "--dataset", "{tmp}/ds"], "--dataset {tmp}/ds: no dataset.json"),
    (["train-reward", "--store", "{tmp}/none"], "--store {tmp}/none: no store.json there"),
    (["train-reward", "--critic", "criticgpt", "--critic-run", "{tmp}/none"], "--critic-run {tmp}/none: no critic.json"),
    (["collect", "--tasks", "reac"], "unknown Meta-World task 'reac'. Closest valid names: reach"),
    (["dataset", "--camera", "corner9"], "unknown camera 'corner9'; valid cameras: corner, corner2"),
    (["train-reward", "--camera", "corner9"], "unknown camera 'corner9'"),
    (["compare-rewards", "--rewards", "env", "--camera", "corner9"], "unknown camera 'corner9'"),
    (["compare-rewards"], "the critic-online row needs --critic-run DIR"),  # the cpu preset's rows include it
])
def test_missing_inputs_are_refused_before_any_work(tmp_path, capsys, argv, message):
    from rlaif_recipes.cli import main

    out = tmp_path / "out"
    argv = [a.format(tmp=tmp_path) for a in argv] + ["--out", str(out)]
    try:
        code = main(argv)
    except SystemExit as exc:  # errors found while parsing exit through argparse
        code = exc.code
    assert code == 2
    assert message.format(tmp=tmp_path) in capsys.readouterr().err
    assert not out.exists()  # nothing was started


@dataclass
class _Run:
    out: str = cfg("runs/x", "output directory")
    steps: int = cfg(3, "an int")
    threads: int = cfg(1, "free: how the run is executed")


def test_a_resumed_run_must_keep_its_settings(tmp_path):
    out = str(tmp_path / "run")
    start_run(_Run(out=out), resumes="ckpt")
    start_run(_Run(out=out, steps=4), resumes="ckpt")  # nothing saved yet: a fresh start, any settings
    assert json.loads((tmp_path / "run" / "config.json").read_text())["steps"] == 4
    (tmp_path / "run" / "ckpt").mkdir()
    start_run(_Run(out=out, steps=4, threads=2), resumes="ckpt")  # a free field may change
    with pytest.raises(InputError, match=r"other settings \(steps: 4 -> 5\); resume it with the same flags "
                                         r"\(--steps 4\)"):
        start_run(_Run(out=out, steps=5), resumes="ckpt")
    assert json.loads((tmp_path / "run" / "config.json").read_text())["steps"] == 4  # the record is kept
    # a run saved before a field existed ran as its default: that is kept, another value is refused
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    del saved["threads"], saved["steps"]
    (tmp_path / "run" / "config.json").write_text(json.dumps(saved))
    with pytest.raises(InputError, match=r"steps: 3 -> 4"):
        start_run(_Run(out=out, steps=4), resumes="ckpt")
    start_run(_Run(out=out, steps=3, threads=2), resumes="ckpt")
    start_run(_Run(out=out, steps=5))  # a recipe that does not resume is not checked
