"""rlaif: reinforcement learning from AI feedback for robot manipulation, on TorchRL.

Importing ``rlaif`` selects MuJoCo's headless GL backend (EGL on a GPU machine,
OSMesa otherwise; override with ``RLAIF_GL``) before anything imports mujoco.
"""

from rlaif.envs.gl import select_gl_backend as _select_gl_backend

_select_gl_backend()

__version__ = "0.1.0"
__all__ = ["__version__"]
