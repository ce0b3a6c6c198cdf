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
