"""Meta-World v3 tasks as TorchRL environments on pixels and state."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from rlaif.envs.gl import select_gl_backend
from rlaif.envs.render import FrameRenderer, RenderConfig, camera_matrix
from rlaif.envs.tasks import get_task

__all__ = ["INFO_KEYS", "CAMERAS", "SEGMENT_CLASSES", "MetaWorldEnv", "StateRenderer", "check_camera", "make_metaworld_env"]

INFO_KEYS: tuple[str, ...] = (
    "near_object",
    "grasp_success",
    "grasp_reward",
    "in_place_reward",
    "obj_to_target",
    "unscaled_reward",
)
"""God's-eye entries written under ``("info", k)``, float32 ``[1]`` each."""

SEGMENT_CLASSES: tuple[str, ...] = ("arm", "task", "goal")
"""What :meth:`MetaWorldEnv.segment_shares` tells apart: the robot's arm and gripper (the subtree of its base link,
the same in every task), the task's own bodies (what a task adds to the scene after the robot: its object, button,
door, drawer or wall) and its goal markers (the sites named ``*goal*``)."""

CAMERAS: tuple[str, ...] = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
"""Cameras of every Meta-World v3 model."""


def check_camera(camera: str) -> str:
    """``camera`` if it is one of :data:`CAMERAS`, else ``ValueError`` listing them (checked before any work)."""
    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; valid cameras: {', '.join(CAMERAS)}")
    return camera

OBS_DIM = 39
ACTION_DIM = 4


def _image_hw(image_size: int | Sequence[int]) -> tuple[int, int]:
    def side(x) -> int:
        if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
            raise TypeError(f"image_size must be an int or a pair of ints, got {image_size!r} "
                            f"({type(x).__name__}); e.g. image_size=84")
        return int(x)

    if isinstance(image_size, (str, bytes)) or not isinstance(image_size, (int, np.integer, Sequence)):
        raise TypeError(f"image_size must be an int or a pair of ints, got {image_size!r} "
                        f"({type(image_size).__name__}); e.g. image_size=84")
    if isinstance(image_size, Sequence):
        if len(image_size) != 2:
            raise ValueError(f"image_size as a sequence must be (H, W), got {image_size!r}")
        h, w = (side(s) for s in image_size)
    else:
        h = w = side(image_size)
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be positive, got {image_size!r}")
    return h, w


class MetaWorldEnv(EnvBase):
    """One Meta-World v3 task as a TorchRL environment.

    Each step applies the action ``action_repeat`` times (Meta-World itself
    simulates 5 physics frames per call); rewards are summed, ``success`` is
    OR-ed over the sub-steps, god's-eye info is that of the last sub-step, and
    one frame is rendered at the end. Episodes truncate at the task's
    ``max_path_length`` (500 Meta-World steps, i.e. ``ceil(500 / action_repeat)``
    env steps) and never terminate unless ``terminate_on_success``.

    Emitted keys (``docs/design.md``): ``pixels`` uint8 ``[3, H, W]``
    (upright; only with ``from_pixels``), ``observation`` float32 ``[39]``,
    ``env_reward`` and ``("next", "reward")`` float32 ``[1]`` (the dense
    Meta-World reward; transforms may overwrite ``reward`` but leave
    ``env_reward``), ``success`` bool ``[1]``, ``("info", k)`` for
    :data:`INFO_KEYS`, and ``done``/``terminated``/``truncated``.

    Args:
        task: a task name, e.g. ``"button-press-wall"`` (``"-v3"`` optional).

    Keyword Args:
        camera: one of :data:`CAMERAS`. Defaults to ``"corner2"``.
        image_size: frame side, or ``(H, W)``. Defaults to 84.
        action_repeat: Meta-World steps per env step. Defaults to 1.
        from_pixels: render ``pixels``. Defaults to ``True``.
        seed: seed for the task's random initial positions (``None``: Meta-World's seed 0, so two unseeded envs
            start alike); ``set_seed`` re-seeds.
        random_init: sample new object/goal positions at each reset (Meta-World's
            ``_freeze_rand_vec=False``). Defaults to ``True``.
        terminate_on_success: end the episode (``terminated``) on success.
        render_config: shadows / reflections / multisampling, see :class:`RenderConfig`.
        gl_backend: ``"egl"``, ``"osmesa"``, ``"glfw"`` or ``None`` (auto).
        sim_state: also return ``"sim_state"`` (float64, :meth:`sim_state`) at every step: what
            :class:`StateRenderer` draws a frame from later, so a state-only run can render what it needs.
        device: torch device of the outputs.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = MetaWorldEnv("reach", image_size=64, seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "pixels"].shape, td["next", "pixels"].dtype
        (torch.Size([3, 3, 64, 64]), torch.uint8)
    """

    def __init__(
        self,
        task: str,
        *,
        camera: str = "corner2",
        image_size: int | Sequence[int] = 84,
        action_repeat: int = 1,
        from_pixels: bool = True,
        seed: int | None = None,
        random_init: bool = True,
        terminate_on_success: bool = False,
        render_config: RenderConfig | None = None,
        gl_backend: str | None = None,
        sim_state: bool = False,
        device: torch.device | str = "cpu",
    ) -> None:
        self.task = get_task(task)
        check_camera(camera)
        if int(action_repeat) < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat!r}")
        self.camera = camera
        self.image_hw = _image_hw(image_size)
        self.action_repeat = int(action_repeat)
        self.from_pixels = bool(from_pixels)
        self.terminate_on_success = bool(terminate_on_success)
        self.with_sim_state = bool(sim_state)
        super().__init__(device=device, batch_size=torch.Size([]))

        # Meta-World imports mujoco: pick the GL backend first.
        self.gl_backend = select_gl_backend(gl_backend)
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.task.env_id}-goal-observable"]
        self._mw = cls(seed=0 if seed is None else int(seed))
        self._mw._freeze_rand_vec = not random_init
        self._mw.seeded_rand_vec = True
        self.max_path_length = int(self._mw.max_path_length)
        self.max_episode_steps = math.ceil(self.max_path_length / self.action_repeat)
        self.render_config = render_config
        self._renderer = None
        if self.from_pixels:
            self._make_renderer()
        self._make_specs()
        if seed is not None:
            self.set_seed(int(seed))

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        obs = {
            "observation": Unbounded((OBS_DIM,), dtype=torch.float32, device=self.device),
            "env_reward": Unbounded((1,), dtype=torch.float32, device=self.device),
            "success": Categorical(2, (1,), dtype=torch.bool, device=self.device),
            "info": Composite(
                {k: Unbounded((1,), dtype=torch.float32, device=self.device) for k in INFO_KEYS},
                device=self.device,
            ),
        }
        if self.from_pixels:
            h, w = self.image_hw
            obs["pixels"] = Bounded(0, 255, (3, h, w), dtype=torch.uint8, device=self.device)
        if self.with_sim_state:
            obs["sim_state"] = Unbounded((self.sim_state().size,), dtype=torch.float64, device=self.device)
        self.observation_spec = Composite(obs, device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, (ACTION_DIM,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded((1,), dtype=torch.float32, device=self.device)
        self.full_done_spec = Composite(
            {k: Categorical(2, (1,), dtype=torch.bool, device=self.device) for k in ("done", "terminated", "truncated")},
            device=self.device,
        )

    # ------------------------------------------------------------- internals
    def _make_renderer(self) -> None:
        self._renderer = FrameRenderer(
            self._mw.model, self._mw.data, self.camera, *self.image_hw, config=self.render_config,
            backend=self.gl_backend,
        )

    def render_frame(self) -> np.ndarray:
        """The current state as an upright ``uint8 [H, W, 3]`` frame.

        Works with ``from_pixels=False`` too (the renderer is then made on first
        use), which lets a collector render only every k-th state.
        """
        if self._renderer is None:
            self._make_renderer()
        return self._renderer.render()

    def sim_state(self) -> np.ndarray:
        """Everything a frame of the current state depends on, as one float64 vector: the joint positions and
        velocities, the mocap (the hand's target) and the scene's layout that a reset draws (the bodies' and
        sites' positions, e.g. the button's box or reach's goal). :class:`StateRenderer` draws a frame from it,
        so a run can keep this instead of the frame and render only what it needs later."""
        m, d = self._mw.model, self._mw.data
        return np.concatenate([d.qpos, d.qvel, d.mocap_pos.ravel(), d.mocap_quat.ravel(), m.body_pos.ravel(),
                               m.body_quat.ravel(), m.site_pos.ravel()]).astype(np.float64)

    def camera_matrix(self, camera: str | None = None, image_size: int | Sequence[int] | None = None) -> np.ndarray:
        """:func:`~rlaif.envs.render.camera_matrix` of ``camera`` (default: this env's) for frames of
        ``image_size`` (default: this env's): world points to the pixels of its upright frames, no rendering."""
        import mujoco

        m = self._mw.model
        name = self.camera if camera is None else check_camera(camera)
        h, w = self.image_hw if image_size is None else _image_hw(image_size)
        scratch = mujoco.MjData(m)  # the env's own data keeps its solver state
        scratch.qpos[:] = self._mw.data.qpos
        mujoco.mj_forward(m, scratch)
        return camera_matrix(m, scratch, m.camera(name).id, h, w)

    def segment_shares(self, grid: int) -> np.ndarray:
        """The current frame's layout by :data:`SEGMENT_CLASSES`: ``float32 [3, grid, grid]``, the share of each
        cell of a ``grid x grid`` layout of the frame that shows the arm, the task's bodies and its goal markers
        (MuJoCo's segmentation pass, one extra render). The frame's sides must be multiples of ``grid``."""
        import mujoco

        h, w = self.image_hw
        if grid < 1 or h % grid or w % grid:
            raise ValueError(f"grid {grid} must divide the frame's {h}x{w} pixels")
        if self._renderer is None:
            self._make_renderer()
        if not hasattr(self, "_segment_lut"):
            m = self._mw.model
            parent = m.body_parentid
            arm_root, mocap = m.body("right_arm_base_link").id, m.body("mocap").id

            def under(b: int, root: int) -> bool:
                while b not in (root, 0):
                    b = int(parent[b])
                return b == root

            body = np.array([1 if under(b, arm_root) else 2 if b > mocap else 0 for b in range(m.nbody)])
            geoms = body[m.geom_bodyid] if m.ngeom else np.zeros(0, int)
            sites = np.array([3 if "goal" in m.site(i).name else 0 for i in range(m.nsite)], dtype=int)
            self._segment_lut = (geoms, sites)
        geoms, sites = self._segment_lut
        seg = self._renderer.segment()
        ids, types = seg[..., 0], seg[..., 1]
        label = np.zeros((h, w), dtype=np.int64)
        is_geom, is_site = types == int(mujoco.mjtObj.mjOBJ_GEOM), types == int(mujoco.mjtObj.mjOBJ_SITE)
        label[is_geom] = geoms[ids[is_geom]]
        label[is_site] = sites[ids[is_site]]
        onehot = np.stack([label == c for c in (1, 2, 3)]).astype(np.float32)
        return onehot.reshape(3, grid, h // grid, grid, w // grid).mean((2, 4))

    def randomise_appearance(self, seed: int | None, strength: float = 0.3, camera_jitter: float = 0.0) -> None:
        """Render-time domain randomisation: redraw the scene's colours, lights and (``camera_jitter`` > 0) this
        env's camera position from ``seed``, around the model's own values; ``seed=None`` restores them. Physics
        is untouched (only ``geom_rgba``, ``mat_rgba``, ``site_rgba``, the lights' colours and ``cam_pos`` change),
        so an episode's states do not depend on it.

        Each geom, material and site colour gets per-channel gains in ``[1 - strength, 1 + strength]`` and an
        offset in ``[-strength / 4, strength / 4]`` (clipped to ``[0, 1]``); each light's diffuse and ambient
        colour one gain in ``[1 - strength, 1 + strength]``; the camera a shift of up to ``camera_jitter`` metres
        per axis (the view of a shifted camera differs from :meth:`camera_matrix`'s by that shift). Call it before
        :meth:`reset` (the camera's pose is computed there)."""
        if not 0.0 <= strength <= 1.0 or not 0.0 <= camera_jitter <= 0.1:
            raise ValueError(f"appearance strength must be in [0, 1] and camera_jitter in [0, 0.1] metres, got "
                             f"{strength} and {camera_jitter}")
        m = self._mw.model
        if not hasattr(self, "_appearance"):  # the model's own values, restored and jittered around
            self._appearance = {k: getattr(m, k).copy() for k in
                                ("geom_rgba", "mat_rgba", "site_rgba", "light_diffuse", "light_ambient", "cam_pos")}
        base = self._appearance
        for k, v in base.items():
            getattr(m, k)[:] = v
        if seed is None:
            return
        rng = np.random.default_rng(seed)
        for k in ("geom_rgba", "mat_rgba", "site_rgba"):
            rgb = base[k][:, :3]
            gain = rng.uniform(1 - strength, 1 + strength, rgb.shape)
            shift = rng.uniform(-strength / 4, strength / 4, (len(rgb), 1))
            getattr(m, k)[:, :3] = np.clip(rgb * gain + shift, 0.0, 1.0)
        for k in ("light_diffuse", "light_ambient"):
            getattr(m, k)[:] = np.clip(base[k] * rng.uniform(1 - strength, 1 + strength, (len(base[k]), 1)), 0, 1)
        if camera_jitter:
            cam = m.camera(self.camera).id
            m.cam_pos[cam] = base["cam_pos"][cam] + rng.uniform(-camera_jitter, camera_jitter, 3)

    def set_sim_state(self, state) -> None:
        """Put the simulator in the state :meth:`sim_state` returned (this task's), positions computed (no step
        taken). Changes this env's episode: use a separate env to render stored states (:class:`StateRenderer`)."""
        import mujoco

        m, d = self._mw.model, self._mw.data
        state = np.asarray(state, dtype=np.float64)
        sizes = [m.nq, m.nv, 3 * m.nmocap, 4 * m.nmocap, 3 * m.nbody, 4 * m.nbody, 3 * m.nsite]
        if state.shape != (sum(sizes),):
            raise ValueError(f"a sim_state of {self.task.name} has {sum(sizes)} numbers, got shape "
                             f"{tuple(state.shape)}: it was recorded on another task")
        parts = np.split(state, np.cumsum(sizes)[:-1])
        d.qpos[:], d.qvel[:] = parts[0], parts[1]
        d.mocap_pos[:], d.mocap_quat[:] = parts[2].reshape(-1, 3), parts[3].reshape(-1, 4)
        m.body_pos[:], m.body_quat[:], m.site_pos[:] = (parts[4].reshape(-1, 3), parts[5].reshape(-1, 4),
                                                        parts[6].reshape(-1, 3))
        mujoco.mj_forward(m, d)

    def _pack(self, obs: np.ndarray, env_reward: float, success: bool, info: dict) -> TensorDict:
        out = {
            "observation": torch.as_tensor(obs, dtype=torch.float32),
            "env_reward": torch.tensor([env_reward], dtype=torch.float32),
            "success": torch.tensor([success], dtype=torch.bool),
            "info": {k: torch.tensor([float(info[k])], dtype=torch.float32) for k in INFO_KEYS},
        }
        if self.from_pixels:
            out["pixels"] = torch.from_numpy(self.render_frame()).permute(2, 0, 1).contiguous()
        if self.with_sim_state:
            out["sim_state"] = torch.from_numpy(self.sim_state())
        return TensorDict(out, batch_size=[]).to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        obs, _ = self._mw.reset()
        # God's-eye info of the initial state (no action taken yet).
        _, info = self._mw.evaluate_state(obs, np.zeros(ACTION_DIM, dtype=np.float32))
        td = self._pack(obs, 0.0, False, info)
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        td.update({"done": false.clone(), "terminated": false.clone(), "truncated": false.clone()})
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},) (Meta-World's 3 hand deltas and the gripper), "
                             f"got {tuple(action.shape)}")
        if not np.isfinite(action).all():
            raise ValueError(f"action {action.tolist()} has NaN or infinite entries; a policy produced it (check "
                             "its inputs and losses for NaN)")
        action = np.clip(action, -1.0, 1.0)
        total, success, truncated = 0.0, False, False
        for _ in range(self.action_repeat):
            obs, reward, _, truncated, info = self._mw.step(action)
            total += float(reward)
            success = success or bool(info["success"])
            if truncated:
                break
        td = self._pack(obs, total, success, info)
        terminated = success and self.terminate_on_success
        td.set("reward", td.get("env_reward").clone())
        td.set("terminated", torch.tensor([terminated], dtype=torch.bool, device=self.device))
        td.set("truncated", torch.tensor([bool(truncated) and not terminated], dtype=torch.bool, device=self.device))
        td.set("done", torch.tensor([terminated or bool(truncated)], dtype=torch.bool, device=self.device))
        return td

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._mw.seed(int(seed))

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None
        if getattr(self, "_mw", None) is not None:
            self._mw.close()
        super().close(raise_if_closed=raise_if_closed)


def make_metaworld_env(task: str, **kwargs) -> MetaWorldEnv:
    """Build a Meta-World v3 task as a TorchRL env.

    Takes the arguments of :class:`MetaWorldEnv` (``camera``, ``image_size``,
    ``action_repeat``, ``from_pixels``, ``seed``, ``random_init``,
    ``terminate_on_success``, ``render_config``, ``gl_backend``, ``sim_state``, ``device``),
    all keyword-only.

    Examples:
        >>> from torchrl.envs import TransformedEnv, SuccessReward
        >>> env = TransformedEnv(make_metaworld_env("button-press-wall", seed=0), SuccessReward())
        >>> env.rollout(2)["next", "reward"].shape
        torch.Size([2, 1])
    """
    return MetaWorldEnv(task, **kwargs)


class StateRenderer:
    """Frames of stored simulator states (:meth:`MetaWorldEnv.sim_state`), from an env of its own.

    A run that keeps ``sim_state`` in its replay instead of frames (``MetaWorldEnv(sim_state=True)``, no
    rendering per step) renders only the states it needs later, e.g. the segments a teacher that watches video is
    asked about. The frames equal those the env would have rendered at the same camera and size.

    Args:
        task: the task the states were recorded on.

    Keyword Args:
        camera, image_size, render_config, gl_backend: as :class:`MetaWorldEnv`'s.
    """

    def __init__(self, task: str, *, camera: str = "corner2", image_size: int | Sequence[int] = 84,
                 render_config: RenderConfig | None = None, gl_backend: str | None = None) -> None:
        self.env = MetaWorldEnv(task, camera=camera, image_size=image_size, from_pixels=True, seed=0,
                                render_config=render_config, gl_backend=gl_backend)
        self.env.reset()

    def __call__(self, states) -> torch.Tensor:
        """uint8 frames ``[..., 3, H, W]`` of float64 states ``[..., D]``."""
        states = torch.as_tensor(states, dtype=torch.float64)
        flat = states.reshape(-1, states.shape[-1])
        frames = []
        for state in flat.numpy():
            self.env.set_sim_state(state)
            frames.append(torch.from_numpy(self.env.render_frame()).permute(2, 0, 1))
        h, w = self.env.image_hw
        out = torch.stack(frames) if frames else torch.zeros(0, 3, h, w, dtype=torch.uint8)
        return out.reshape(*states.shape[:-1], 3, h, w)

    def close(self) -> None:
        self.env.close()
