import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import rlaif  # noqa: E402,F401  (selects the GL backend before torchrl imports mujoco)
import torch  # noqa: E402

torch.set_num_threads(1)


def assert_image(path, min_hw=(100, 100)):
    """Decode an image file and check it is at least ``min_hw`` and not blank (several distinct colours)."""
    import cv2
    import numpy as np

    img = cv2.imread(str(path))
    assert img is not None, f"{path} does not decode as an image"
    assert img.shape[0] >= min_hw[0] and img.shape[1] >= min_hw[1], f"{path}: {img.shape} < {min_hw}"
    assert float(img.std()) > 5 and len(np.unique(img.reshape(-1, 3), axis=0)) > 10, f"{path} is blank"
    return img


def cli_refusal(capsys, *argv):
    """Run ``rlaif ARGV`` in this process (the CLI's own ``main``: parsing, config checks, the recipe's input
    checks) and return ``(exit status, stderr)``. Costs no interpreter start-up, unlike a subprocess; each test
    that uses it also runs one case through a real process."""
    from rlaif_recipes.cli import main

    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's error path
        code = exc.code
    return code, capsys.readouterr().err


def run_bench(script, *args, results, timeout=300):
    """Run ``benchmarks/SCRIPT`` in a subprocess with its result files written under ``results``."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, RLAIF_BENCH_RESULTS=str(results))
    path = Path(__file__).resolve().parent.parent / "benchmarks" / script
    return subprocess.run([sys.executable, str(path), *args], capture_output=True, text=True, timeout=timeout, env=env)
