"""A small resumable workflow engine: stages, content hashes, a manifest, staleness, typed overrides.

A *stage* is a recipe module (``CONFIG`` dataclass + ``run(config)``) that
writes one directory below a run directory and reads the outputs of the
stages it names as inputs. :func:`run_stages` runs stages in order and
records in ``RUN/manifest.json`` each stage's settings, the sha256 of its
inputs (= the outputs of the stages it reads) and of its outputs, and its
timing. On a rerun a stage is *fresh* (skipped) when it is done with the
same settings and inputs and its outputs are unchanged on disk; an
interrupted stage with the same settings *resumes* (each recipe resumes
from its own checkpoints); any other stage *restarts* from an empty
directory. :func:`stage_state` says which and why (``--dry-run``).

``recipes/pipeline.py`` is the seed paper's stage list and presets on top of this.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import platform
import re
import shutil
import subprocess
import time
import typing
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

from rlaif.utils.config import field_caster
from rlaif.utils.io import atomic_write_text

__all__ = ["Stage", "UNHASHED_DIRS", "tree_digest", "Manifest", "first_difference", "environment_record",
           "settings_without", "settings_defaults",
           "stage_state", "join_overrides", "parse_overrides", "run_stages", "launch_torchrun"]

UNHASHED_DIRS = frozenset({"logs", "state", "checkpoint", "replay_scratch"})
"""Directories inside stage outputs that hold resume state or logs, not results: not hashed."""


@dataclass(frozen=True)
class Stage:
    name: str
    module: str
    """Python module with ``CONFIG`` and ``run(config)``."""
    directory: str
    """Below the run directory."""
    inputs: tuple[str, ...]
    """Stages whose outputs it reads."""
    required: tuple[str, ...]
    """Files (relative to the stage directory) a finished stage has; ``{task}`` expands over the tasks."""
    description: str

    @property
    def config_class(self) -> type:
        return importlib.import_module(self.module).CONFIG


# ------------------------------------------------------------------ hashing
def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tree_digest(root: Path, base: Path, cache: dict[str, dict] | None = None,
                unhashed: frozenset[str] = UNHASHED_DIRS) -> dict[str, Any]:
    """sha256 over the (path, content hash) of every file below ``root`` except resume state and logs.

    ``cache`` maps a path (relative to ``base``) to its last ``size``/``mtime_ns``/``sha256``, so an
    unchanged file is not read again (the same shortcut git's index takes)."""
    cache = {} if cache is None else cache
    digest, count, total = hashlib.sha256(), 0, 0
    files = []
    if root.is_dir():
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(n for n in dirnames if n not in unhashed and not n.startswith("."))
            files += [Path(dirpath) / n for n in filenames if not n.startswith(".") and not n.endswith(".tmp")]
    for path in sorted(files):
        rel = path.relative_to(base).as_posix()
        st = path.stat()
        hit = cache.get(rel)
        if hit and hit["size"] == st.st_size and hit["mtime_ns"] == st.st_mtime_ns:
            sha = hit["sha256"]
        else:
            sha = _sha256_file(path)
            cache[rel] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha}
        digest.update(f"{rel}\0{sha}\n".encode())
        count, total = count + 1, total + st.st_size
    return {"sha256": digest.hexdigest(), "files": count, "bytes": total}


# ------------------------------------------------------------------ manifest
class Manifest:
    """``RUN/manifest.json``, rewritten atomically after every change; hash cache in ``RUN/.pipeline/``."""

    def __init__(self, run_dir: Path) -> None:
        self.path, self.cache_path = run_dir / "manifest.json", run_dir / ".pipeline" / "hashes.json"
        self.data: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {"stages": {}}
        self.cache: dict[str, dict] = json.loads(self.cache_path.read_text()) if self.cache_path.exists() else {}

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps(self.data, indent=2))
        atomic_write_text(self.cache_path, json.dumps(self.cache, indent=2))

    def stage(self, name: str) -> dict[str, Any] | None:
        return self.data["stages"].get(name)


def first_difference(a: Any, b: Any, prefix: str = "") -> str:
    """``"path.to.field: old -> new"`` of the first difference between two JSON values."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k, "<unset>") != b.get(k, "<unset>"):
                return first_difference(a.get(k, "<unset>"), b.get(k, "<unset>"), f"{prefix}{k}.")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return first_difference(x, y, f"{prefix}{i}.")
    return f"{prefix.rstrip('.')}: {a!r} -> {b!r}"


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def environment_record(packages: Sequence[str] = ("rlaif", "torch", "torchrl", "tensordict", "transformers",
                                                  "tokenizers", "metaworld", "mujoco", "gymnasium", "numpy",
                                                  "opencv-python-headless", "safetensors")) -> dict[str, Any]:
    """Package versions, the git commit of this checkout (``+dirty`` with uncommitted changes), the machine."""
    from importlib.metadata import PackageNotFoundError, version

    import torch

    versions = {"python": platform.python_version()}
    for pkg in packages:
        try:
            versions[pkg] = version(pkg)
        except PackageNotFoundError:
            versions[pkg] = "not installed"
    root = Path(__file__).resolve().parents[2]
    commit = None
    try:
        proc = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        if proc.returncode == 0:
            commit = proc.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    machine = {"platform": platform.platform(), "cpus": os.cpu_count(), "cuda": torch.cuda.is_available()}
    if machine["cuda"]:
        machine["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    return {"versions": versions, "git_commit": commit, "machine": machine}


# ------------------------------------------------------------------ staleness
def settings_defaults(configs: list[Any]) -> list[dict]:
    """Each recipe config's field defaults, as JSON like :func:`settings_without`'s settings."""
    out = []
    for c in configs:
        row = {}
        for f in dataclasses.fields(c):
            if f.default is not dataclasses.MISSING:
                value = f.default
            elif f.default_factory is not dataclasses.MISSING:
                value = f.default_factory()
            else:
                continue
            value = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
            row[f.name] = json.loads(json.dumps(value))
        out.append(row)
    return out


def _as_recorded(recorded: Any, settings: list[dict], defaults: list[dict] | None) -> list[dict]:
    """``settings`` without the fields a record of the same configs lacks while they hold their defaults: a
    stage recorded before a field existed ran as its default (a new field's default keeps what came before)."""
    if not defaults or not isinstance(recorded, list) or len(recorded) != len(settings):
        return settings
    return [{k: v for k, v in now.items() if k in rec or k not in dflt or dflt[k] != v} if isinstance(rec, dict)
            else now for rec, now, dflt in zip(recorded, settings, defaults)]


def stage_state(manifest: Manifest, run_dir: Path, stage: Stage, settings: list[dict],
                forced: bool, defaults: list[dict] | None = None) -> tuple[str, str]:
    """``(state, reason)``; state is ``fresh``, ``resume`` (interrupted, same settings) or ``restart``.
    ``defaults`` (:func:`settings_defaults`): a field the stage's record lacks counts as unchanged while it holds
    its default."""
    rec = manifest.stage(stage.name)
    inputs = {dep: (manifest.stage(dep) or {}).get("outputs", {}).get("sha256") for dep in stage.inputs}
    if rec is None:
        return "restart", "never run"
    settings = _as_recorded(rec.get("configs"), settings, defaults)
    if rec.get("configs") != settings:
        return "restart", "settings changed (" + first_difference(rec.get("configs"), settings) + ")"
    if rec.get("inputs") != inputs:
        changed = [d for d in stage.inputs if rec.get("inputs", {}).get(d) != inputs[d]]
        return "restart", f"inputs changed ({', '.join(changed)})"
    if forced:
        return "restart", "forced (--force)"
    if rec.get("status") != "done":
        return "resume", "interrupted; resuming from its checkpoints"
    now = tree_digest(run_dir / stage.directory, run_dir, manifest.cache)
    if now["sha256"] != rec.get("outputs", {}).get("sha256"):
        return "restart", "outputs missing or modified on disk"
    return "fresh", "done, same settings and inputs, outputs unchanged"


# ------------------------------------------------------------------ overrides
_OVERRIDE = re.compile(r"^([a-z][a-z-]*)\.([a-z_][a-z0-9_-]*)=(.*)$", re.S)


def join_overrides(items: Sequence[str]) -> list[str]:
    """A CLI splits tuple flags on commas; glue back the pieces of comma-valued entries (``a.b=x,y``)."""
    joined: list[str] = []
    for item in items:
        if _OVERRIDE.match(item) or not joined:
            joined.append(item)
        else:
            joined[-1] += "," + item
    return joined


def parse_overrides(items: Sequence[str], stages: dict[str, Stage],
                    owned: dict[str, set[str]] | None = None) -> dict[str, dict[str, Any]]:
    """``STAGE.FIELD=VALUE`` strings -> ``{stage: {field: typed value}}``, checked against the stage configs.

    ``owned``: per stage, fields the pipeline sets itself (refused)."""
    owned = owned or {}
    result: dict[str, dict[str, Any]] = {}
    for item in items:
        m = _OVERRIDE.match(item)
        if not m:
            raise ValueError(f"override {item!r} is not STAGE.FIELD=VALUE (e.g. finetune.epochs=4)")
        name, field, value = m.group(1), m.group(2).replace("-", "_"), m.group(3)
        if name not in stages:
            raise ValueError(f"override {item!r}: unknown stage {name!r}; stages: {', '.join(stages)}")
        hints = typing.get_type_hints(stages[name].config_class)
        if field not in hints:
            raise ValueError(f"override {item!r}: {name} has no field {field!r}; see `rlaif {name} --help`")
        if field in owned.get(name, set()):
            raise ValueError(f"override {item!r}: the pipeline sets {name}.{field} itself")
        tp = hints[field]
        if tp is bool or (typing.get_origin(tp) is typing.Union and set(typing.get_args(tp)) == {bool, type(None)}):
            if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(f"override {item!r}: {field} is a switch; give true or false")
            typed = value.lower() in ("true", "1", "yes")
        else:
            try:
                typed = field_caster(tp)(value)
            except ValueError as exc:
                raise ValueError(f"override {item!r}: {exc}") from None
        result.setdefault(name, {})[field] = typed
    return result


# ------------------------------------------------------------------ running
def launch_torchrun(module_args: Sequence[str], procs: int, config: dict, config_file: Path) -> None:
    """``torchrun --standalone --nproc-per-node procs -m MODULE_ARGS --config FILE`` with ``config`` as FILE."""
    import sys

    atomic_write_text(config_file, json.dumps(config, indent=2))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(procs), "-m",
           *module_args, "--config", str(config_file)]
    print("[pipeline] " + " ".join(cmd), flush=True)
    if subprocess.run(cmd).returncode != 0:
        raise SystemExit(f"[pipeline] {' '.join(module_args)} failed under torchrun (see its output above)")


def run_stages(run_dir: Path, stages: Sequence[Stage], chosen: Sequence[Stage], *,
               configs_of: Callable[[Stage], list[Any]], settings_of: Callable[[list[Any]], list[dict]],
               run_stage: Callable[[Stage, list[Any]], None], forced: Sequence[str] = (),
               tasks: Sequence[str] = (), header: dict | None = None, logger=None) -> list[tuple[str, str, float]]:
    """Run ``chosen`` (a subsequence of ``stages``) in order, skipping fresh ones; returns ``(stage, ran|fresh,
    seconds)`` rows. ``header`` is merged into the manifest first (with :func:`environment_record`)."""
    manifest = Manifest(run_dir)
    names = {s.name for s in chosen}
    for stage in chosen:  # a stage run on its own needs what it reads
        missing = [d for d in stage.inputs if d not in names and (manifest.stage(d) or {}).get("status") != "done"]
        if missing:
            raise SystemExit(f"stage {stage.name} reads {', '.join(missing)}, which has not finished in {run_dir}; "
                             f"run `rlaif pipeline --out {run_dir} --stages {','.join(missing)}` first")
    manifest.data.update({**(header or {}), "created": manifest.data.get("created", _now()), **environment_record(),
                          "stage_order": [s.name for s in stages]})
    manifest.save()
    t_start = time.time()
    summary = []
    for i, stage in enumerate(chosen, 1):
        configs = configs_of(stage)
        settings = settings_of(configs)
        state, reason = stage_state(manifest, run_dir, stage, settings, stage.name in forced,
                                    settings_defaults(configs))
        head = f"[pipeline {i}/{len(chosen)}] {stage.name}: {stage.description}"
        if state == "fresh":
            print(f"{head} -- fresh, skipped", flush=True)
            summary.append((stage.name, "fresh", manifest.stage(stage.name).get("seconds", 0.0)))
            continue
        print(f"{head} -- running ({reason}); elapsed {(time.time() - t_start) / 60:.1f} min", flush=True)
        target = run_dir / stage.directory
        if state == "restart" and target.exists():
            shutil.rmtree(target)
        inputs = {dep: manifest.stage(dep)["outputs"]["sha256"] for dep in stage.inputs}
        previous = manifest.stage(stage.name) or {}
        seconds_before = previous.get("seconds", 0.0) if state == "resume" else 0.0
        manifest.data["stages"][stage.name] = {"status": "running", "configs": settings, "inputs": inputs,
                                               "started": _now(), "seconds": seconds_before}
        manifest.save()
        t0 = time.time()
        run_stage(stage, configs)
        required = [r.format(task=t) for r in stage.required for t in (tasks if "{task}" in r else [None])]
        absent = [r for r in required if not (target / r).exists()]
        if absent:
            raise SystemExit(f"[pipeline] stage {stage.name} finished without {', '.join(absent)} in {target}")
        seconds = seconds_before + time.time() - t0
        rec = manifest.data["stages"][stage.name]
        rec.update(status="done", finished=_now(), seconds=round(seconds, 2),
                   outputs=tree_digest(target, run_dir, manifest.cache))
        manifest.save()
        if logger is not None:
            logger.log_scalar(f"seconds/{stage.name}", seconds, step=i)
        print(f"[pipeline {i}/{len(chosen)}] {stage.name} done in {seconds / 60:.1f} min", flush=True)
        summary.append((stage.name, "ran", seconds))
    return summary


def settings_without(configs: list[Any], free: set[str]) -> list[dict]:
    """JSON settings of recipe configs without the fields that change how a stage runs, not what it makes."""
    return [{k: v for k, v in json.loads(json.dumps(dataclasses.asdict(c))).items() if k not in free}
            for c in configs]
