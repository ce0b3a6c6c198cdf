"""Meta-World tasks as TorchRL environments (pixels, state, success, god's-eye info)."""

from rlaif.envs.gl import GLBackendError, select_gl_backend
from rlaif.envs.metaworld import CAMERAS, INFO_KEYS, SEGMENT_CLASSES, MetaWorldEnv, StateRenderer, make_metaworld_env
from rlaif.envs.render import FrameRenderer, RenderConfig, camera_matrix, project_points
from rlaif.envs.tasks import ALL_TASKS, TASKS, TEST_TASKS, TRAIN_TASKS, TaskInfo, get_task, task_split

__all__ = [
    "ALL_TASKS",
    "CAMERAS",
    "FrameRenderer",
    "GLBackendError",
    "INFO_KEYS",
    "SEGMENT_CLASSES",
    "MetaWorldEnv",
    "RenderConfig",
    "StateRenderer",
    "TASKS",
    "TEST_TASKS",
    "TRAIN_TASKS",
    "TaskInfo",
    "camera_matrix",
    "get_task",
    "make_metaworld_env",
    "project_points",
    "select_gl_backend",
    "task_split",
]
