import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import rlaif  # noqa: E402,F401  (selects the GL backend before torchrl imports mujoco)
import torch  # noqa: E402

torch.set_num_threads(1)
