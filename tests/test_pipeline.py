"""`rlaif pipeline --preset smoke` end to end (real Meta-World, real recipes), its manifest and staleness rules,
a killed stage resuming, and the report checked in headless Chromium."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import cli_refusal

from rlaif_recipes.pipeline import PipelineConfig, parse_overrides
from rlaif.pipeline import join_overrides as _join_overrides, tree_digest

STAGES = ["dataset", "finetune", "evaluate-critic", "train-reward", "compare-rewards", "report"]


def _pipeline(run_dir, *extra, timeout=600):
    cmd = [sys.executable, "-m", "rlaif_recipes.cli", "pipeline", "--preset", "smoke", "--out", str(run_dir),
           "--no-progress", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _ran(stdout):
    return [line.split("] ")[1].split(":")[0] for line in stdout.splitlines()
            if line.startswith("[pipeline") and "-- running" in line]


@pytest.fixture(scope="module")
def _finished_run(tmp_path_factory):
    """One smoke pipeline run, and a pristine copy of it."""
    out = tmp_path_factory.mktemp("pipeline") / "run"
    proc = _pipeline(out)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert _ran(proc.stdout) == STAGES
    pristine = out.parent / "pristine"
    shutil.copytree(out, pristine, symlinks=True)  # copy2: contents and mtimes
    return out, pristine


@pytest.fixture
def run_dir(_finished_run):
    """The finished run, restored to its pristine state before each test: tests that change it (overrides,
    kills, edits) do not depend on each other or on their order. Same path, so the manifest's paths hold."""
    out, pristine = _finished_run
    shutil.rmtree(out)
    shutil.copytree(pristine, out, symlinks=True)
    return out


def test_manifest_records_configs_versions_and_hashes(run_dir):
    m = json.loads((run_dir / "manifest.json").read_text())
    assert m["preset"] == "smoke" and m["stage_order"] == STAGES
    assert {"torch", "torchrl", "tensordict", "metaworld", "mujoco", "transformers"} <= set(m["versions"])
    assert m["seeds"] == {"dataset": 0, "critic": 0, "reward_model": 0, "policy": [0]}
    for name in STAGES:
        rec = m["stages"][name]
        assert rec["status"] == "done" and rec["seconds"] > 0 and rec["outputs"]["files"] > 0
        assert len(rec["outputs"]["sha256"]) == 64
        for dep, digest in rec["inputs"].items():  # inputs are exactly the upstream outputs
            assert digest == m["stages"][dep]["outputs"]["sha256"]
    assert m["stages"]["finetune"]["configs"][0]["dataset"] == str(run_dir / "dataset")
    assert m["stages"]["train-reward"]["configs"][0]["critic"] == "criticgpt"
    assert m["stages"]["compare-rewards"]["configs"][0]["reward_models"] == [
        f"criticgpt={run_dir / 'reward'}/{{task}}/reward_model"]
    results = json.loads((run_dir / "policy" / "results.json").read_text())
    assert [r["reward"] for r in results["results"]] == ["sparse", "liv (compact)", "reward_model (criticgpt)"]
    # the hashed outputs are what the manifest says: recomputing gives the same digest
    assert tree_digest(run_dir / "critic", run_dir)["sha256"] == m["stages"]["finetune"]["outputs"]["sha256"]


def test_rerun_skips_fresh_stages_and_dry_run_explains(run_dir):
    before = json.loads((run_dir / "manifest.json").read_text())["stages"]
    proc = _pipeline(run_dir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _ran(proc.stdout) == [] and proc.stdout.count("fresh, skipped") == 6
    after = json.loads((run_dir / "manifest.json").read_text())["stages"]
    assert {k: v["finished"] for k, v in after.items()} == {k: v["finished"] for k, v in before.items()}
    # an altered output makes its stage stale (and only that one, until it reruns)
    target = run_dir / "reward" / "reach" / "reward_quality.json"
    saved = target.read_bytes()
    target.write_bytes(saved + b" ")
    dry = _pipeline(run_dir, "--dry-run")
    states = {line.split()[0]: line.split()[1] for line in dry.stdout.splitlines() if line.strip()}
    assert states == {**{s: "fresh" for s in STAGES}, "train-reward": "restart"}
    assert "outputs missing or modified" in dry.stdout
    target.write_bytes(saved)
    dry = _pipeline(run_dir, "--dry-run")
    assert dry.stdout.count("fresh") == 6


def test_changed_settings_rerun_that_stage_and_what_reads_it(run_dir):
    proc = _pipeline(run_dir, "--overrides", "evaluate-critic.max_pairs=2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _ran(proc.stdout) == ["evaluate-critic", "report"]  # the reward and policy stages do not read Table 1
    assert "settings changed (0.max_pairs: 4 -> 2)" in proc.stdout
    table = json.loads((run_dir / "table1" / "table1.json").read_text())
    assert all(s["pairs"] <= 2 for row in table.values() for split, s in row.items() if split != "train")
    assert all(row["train"]["pairs"] <= 4 for row in table.values())  # train_max_pairs, unchanged


def test_a_killed_stage_resumes_keeping_its_finished_work(run_dir):
    first = run_dir / "policy" / "runs" / "reach" / "sparse" / "seed0" / "metrics.json"
    args = [sys.executable, "-m", "rlaif_recipes.cli", "pipeline", "--preset", "smoke", "--out", str(run_dir),
            "--no-progress", "--force", "compare-rewards"]
    t0 = time.time_ns()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    redone = lambda: first.exists() and first.stat().st_mtime_ns > t0  # noqa: E731  (the forced rerun wrote it)
    deadline = time.time() + 300
    while not redone() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert redone(), "the forced compare-rewards stage never finished its first policy run"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    stamp = first.stat().st_mtime_ns
    rec = json.loads((run_dir / "manifest.json").read_text())["stages"]["compare-rewards"]
    assert rec["status"] == "running"
    again = _pipeline(run_dir)
    assert again.returncode == 0, again.stderr[-3000:]
    # the resumed stage finishes; the report follows only if its outputs came out different
    assert _ran(again.stdout)[:1] == ["compare-rewards"] and "interrupted; resuming" in again.stdout
    assert first.stat().st_mtime_ns == stamp  # the finished policy run was kept, not redone
    assert json.loads((run_dir / "manifest.json").read_text())["stages"]["compare-rewards"]["status"] == "done"


def test_one_stage_on_its_own(run_dir, tmp_path):
    proc = _pipeline(run_dir, "--stages", "report", "--force", "report")
    assert proc.returncode == 0 and _ran(proc.stdout) == ["report"], proc.stderr[-2000:]
    proc = _pipeline(tmp_path / "empty", "--stages", "finetune")
    assert proc.returncode != 0 and "reads dataset, which has not finished" in proc.stderr


def test_bad_input_is_refused_at_the_boundary(tmp_path, capsys):
    cases = [
        (["--preset", "paper"], "needs --llava-dir DIR"),
        (["--overrides", "finetune.out=elsewhere"], "the pipeline sets finetune.out itself"),
        (["--overrides", "finetune.epochz=3"], "finetune has no field 'epochz'"),
        (["--overrides", "finetune.epochs=many"], "finetune.epochs=many"),
        (["--stages", "dance"], "unknown stage 'dance'"),
        # a value the stage's own config refuses, before any stage runs
        (["--overrides", "dataset.pairs_per_task=0"], "the dataset stage's settings"),
        (["--overrides", f"dataset.snapshots={tmp_path / 'no_runs'}"], "no such directory"),
    ]
    for i, (extra, message) in enumerate(cases):
        if i == 0:  # through a real process once: the exit status and message a shell sees
            proc = subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", "pipeline", "--out", str(tmp_path / "x"),
                                   *extra], capture_output=True, text=True, timeout=120)
            code, err = proc.returncode, proc.stderr
        else:
            code, err = cli_refusal(capsys, "pipeline", "--out", str(tmp_path / "x"), *extra)
        assert code != 0 and message in err and "Traceback" not in err, (extra, err[-1500:])
        assert not (tmp_path / "x").exists()
    if not __import__("torch").cuda.is_available():  # the paper preset needs a GPU: said before any work
        proc = subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", "pipeline", "--preset", "paper", "--out",
                               str(tmp_path / "p"), "--llava-dir", str(tmp_path)], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode != 0 and "torch sees none here" in proc.stderr
        assert not (tmp_path / "p" / "dataset").exists()


def test_dry_run_on_a_fresh_checkout_lists_every_stage_and_creates_nothing(tmp_path, capsys):
    """`rlaif pipeline --dry-run` where no run exists yet: the default --out and a new one, from a bare folder."""
    for extra in ([], ["--out", "runs/new"]):
        proc = subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", "pipeline", "--dry-run", *extra],
                              cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        rows = [line.split() for line in proc.stdout.splitlines() if line.strip()]
        assert [r[0] for r in rows] == STAGES and all(" ".join(r[2:]) == "never run" for r in rows), proc.stdout
        assert list(tmp_path.iterdir()) == []  # nothing written, not even the run directory
    # the report's own command still refuses a missing run directory, as a usage error
    code, err = cli_refusal(capsys, "report", str(tmp_path / "nowhere"))
    assert code == 2 and "run directory" in err and "does not exist" in err and "Traceback" not in err


def test_overrides_parse_into_typed_fields():
    joined = _join_overrides(["compare-rewards.rewards=sparse", "env", "finetune.epochs=2.5",
                              "compare-rewards.reward_models=a=DIR"])
    assert joined == ["compare-rewards.rewards=sparse,env", "finetune.epochs=2.5", "compare-rewards.reward_models=a=DIR"]
    parsed = parse_overrides(joined[:2] + ["finetune.progress=false", "evaluate-critic.max_pairs=none"])
    assert parsed == {"compare-rewards": {"rewards": ("sparse", "env")},
                      "finetune": {"epochs": 2.5, "progress": False}, "evaluate-critic": {"max_pairs": None}}
    assert PipelineConfig(preset="smoke").tasks == ("reach",)


def test_cpu_preset_wires_the_online_critic_row(tmp_path):
    """The cpu preset's policy stage learns a reward online from the pipeline's own critic, before that critic
    exists (configs are built at planning time, inputs are checked when a stage runs)."""
    from rlaif_recipes.pipeline import _BY_NAME, stage_configs

    config = PipelineConfig(preset="cpu", out=str(tmp_path / "run"))
    [cmp] = stage_configs(config, tmp_path / "run", _BY_NAME["compare-rewards"])
    assert "preference" in cmp.rewards and cmp.online_teachers == ("criticgpt",)
    assert {"env", "sparse"} <= set(cmp.rewards)  # the dense baseline and sparse success beside it
    assert cmp.teacher_render == "queries"  # the critic's frames rendered from the replay's states, not every step
    assert cmp.critic_run == str(tmp_path / "run" / "critic") and cmp.segment % cmp.segment_stride == 0
    assert "finetune" in _BY_NAME["compare-rewards"].inputs  # a new critic makes the policy stage stale


def test_tree_digest_tracks_content_not_logs(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.json").write_text("1")
    (tmp_path / "a" / "logs").mkdir()
    cache = {}
    d0 = tree_digest(tmp_path / "a", tmp_path, cache)
    (tmp_path / "a" / "logs" / "run.csv").write_text("noise")
    assert tree_digest(tmp_path / "a", tmp_path, cache) == d0
    (tmp_path / "a" / "x.json").write_text("2")
    assert tree_digest(tmp_path / "a", tmp_path, cache)["sha256"] != d0["sha256"]
    assert set(cache) == {"a/x.json"}


# ------------------------------------------------------------------ the report, in a real browser
def _browser():
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not (chromium and driver):
        pytest.fail("the report test needs Debian's chromium and chromium-driver: "
                    "`apt-get install -y chromium chromium-driver` (scripts/setup.sh does it when run as root)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--mute-audio"):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=options)


def test_report_loads_in_headless_chromium_with_its_figures_and_video(run_dir):
    page = run_dir / "report" / "report.html"
    browser = _browser()
    try:
        browser.get(page.as_uri())
        deadline = time.time() + 30
        state = None
        while time.time() < deadline:
            state = browser.execute_script("""
                const imgs = [...document.images];
                const v = document.querySelector('video');
                return {title: document.title, h2: [...document.querySelectorAll('h2')].map(h => h.textContent),
                        images: imgs.length, loaded: imgs.filter(i => i.complete && i.naturalWidth > 0).length,
                        external: [...document.querySelectorAll('[src]')].filter(e => !e.src.startsWith('data:')).length,
                        video: v && {ready: v.readyState, duration: v.duration, width: v.videoWidth,
                                     error: v.error && v.error.code}};""")
            if state["video"] and (state["video"]["ready"] >= 1 or state["video"]["error"]) \
                    and state["loaded"] == state["images"]:
                break
            time.sleep(0.2)
    finally:
        browser.quit()
    assert state["title"].startswith("rlaif")
    for section in ("Table 1: the critic's judgement accuracy", "Where the critic's judgement fails: diagnostics",
                    "A test pair, as the critic saw it",
                    "Reward quality (Figure 5 style)", "Policy learning (Figures 3 and 4 style)", "Manifest"):
        assert section in state["h2"]
    # reward quality, success curves and one frames strip, all decoded; nothing fetched from outside the file
    assert state["images"] >= 3 and state["loaded"] == state["images"] and state["external"] == 0
    assert state["video"]["error"] is None and state["video"]["ready"] >= 1
    assert state["video"]["duration"] > 0 and state["video"]["width"] > 0
    md = (run_dir / "report" / "report.md").read_text()
    links = [part.split(")")[0] for part in md.split("](")[1:]]
    assert links and all((run_dir / "report" / link).exists() for link in links)
    assert "| CriticGPT |" in md and "0.999" in md  # ours and the paper's Table 1
    assert "final success [95% CI]" in md and "- sparse [95% CI]" in md  # the policy table, with its intervals
    assert "Frame oracle" in md and "Verdict source" in md  # the diagnostics' lines
    assert "read in both orders" in md and (run_dir / "table1" / "table1_both_orders.json").exists()


def test_finetune_stage_under_torchrun(run_dir):
    """Two gloo processes through the pipeline's torchrun launch (on its own copy of the finished run)."""
    proc = _pipeline(run_dir, "--stages", "finetune", "--force", "finetune", "--finetune-procs", "2")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "torch.distributed.run" in proc.stdout and _ran(proc.stdout) == ["finetune"]
    rec = json.loads((run_dir / "manifest.json").read_text())["stages"]["finetune"]
    assert rec["status"] == "done" and (run_dir / "critic" / "checkpoints" / "frac_1").is_dir()


def test_a_field_added_after_a_stage_ran_leaves_it_fresh_at_its_default(tmp_path):
    """A stage recorded before a recipe field existed ran as that field's default: the same settings while the
    field holds it (no restart after an upgrade), a change once it does not."""
    import dataclasses

    from rlaif.pipeline import Manifest, Stage, settings_defaults, settings_without, stage_state

    @dataclasses.dataclass
    class Config:
        a: int = 1
        added: bool = False
        threads: int = 1

    manifest = Manifest(tmp_path)
    manifest.data["stages"]["s"] = {"configs": [{"a": 1}], "inputs": {"up": "old"}, "status": "done"}
    manifest.data["stages"]["up"] = {"outputs": {"sha256": "new"}}
    stage = Stage("s", "rlaif_recipes.report", "s", ("up",), (), "a stage")

    def state(config):
        configs = [config]
        return stage_state(manifest, tmp_path, stage, settings_without(configs, {"threads"}), False,
                           settings_defaults(configs))

    assert state(Config()) == ("restart", "inputs changed (up)")  # past the settings check: the same settings
    assert state(Config(added=True)) == ("restart", "settings changed (0.added: '<unset>' -> True)")
    assert state(Config(a=2))[1] == "settings changed (0.a: 1 -> 2)"
