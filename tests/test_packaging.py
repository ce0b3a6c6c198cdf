"""How the project installs: the recipes under the project's own name (``rlaif_recipes``), no global ``recipes``."""

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_is_installed_and_the_recipes_under_the_projects_name():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "rlaif").rglob("__init__.py")}
    listed = set(setuptools["packages"])
    assert on_disk <= listed, f"add {sorted(on_disk - listed)} to [tool.setuptools] packages in pyproject.toml"
    assert setuptools["package-dir"] == {"rlaif_recipes": "recipes"} and "rlaif_recipes" in listed
    assert "recipes" not in listed


def test_outside_the_checkout_recipes_is_no_module_and_rlaif_recipes_is(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    code = ("import importlib.util, rlaif_recipes.cli, rlaif_recipes.pipeline; "
            "print(importlib.util.find_spec('recipes'), rlaif_recipes.cli.__file__)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    spec, where = proc.stdout.split()
    assert spec == "None" and Path(where) == ROOT / "recipes" / "cli.py"
