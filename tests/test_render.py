import os
import subprocess
import sys
import textwrap

import numpy as np
import torch
import pytest

from rlaif.envs import CAMERAS, RenderConfig, make_metaworld_env

RENDER_ALONE = textwrap.dedent(
    """
    import sys, numpy as np, rlaif
    from rlaif.envs import make_metaworld_env
    env = make_metaworld_env("reach", image_size=64, seed=11)
    env.reset()
    np.save(sys.argv[1], env.render_frame())
    """
)


@pytest.mark.parametrize("camera", ["corner", "corner2", "corner3", "corner4"])
def test_frames_are_upright(camera):
    env = make_metaworld_env("reach", camera=camera, image_size=64, seed=0)
    env.reset()
    table = np.array([0.0, 0.6, 0.0])
    above = table + np.array([0.0, 0.0, 0.5])
    # a point higher in the world appears higher (smaller row) in our frames
    assert env._renderer.project(above)[0] < env._renderer.project(table)[0]
    env.close()


@pytest.mark.parametrize("task,size", [("reach", (128, 128)), ("button-press", (96, 144))])
def test_projected_gripper_lands_on_its_pixels(task, size):
    """FrameRenderer.project against MuJoCo's segmentation render of the same state: the projected centres of
    the gripper's geoms fall on the gripper's pixels, and their mean on the pixels' centroid. The random actions
    are seeded, and the frames are large enough for the gripper to cover several pixels (at 64 px it covers
    0-3, which makes a centroid meaningless)."""
    import mujoco

    torch.manual_seed(0)
    env = make_metaworld_env(task, image_size=size, seed=1)
    env.reset()
    for _ in range(10):
        env.rand_step()
    model, data, renderer = env._mw.model, env._mw.data, env._renderer
    seg = mujoco.Renderer(model, *size)
    seg.enable_segmentation_rendering()
    seg.update_scene(data, camera=renderer.camera_id)
    ids = seg.render()[..., 0]
    seg.close()
    if renderer.rotate180:
        ids = ids[::-1, ::-1]
    gripper = {model.body(n).id for n in ("hand", "rightclaw", "rightpad", "leftclaw", "leftpad")}
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] in gripper]
    rows, cols = np.nonzero(np.isin(ids, geoms))
    assert rows.size >= 2
    projected = renderer.project(np.stack([data.geom_xpos[g] for g in geoms]))
    assert np.abs(projected.mean(0) - [rows.mean() + 0.5, cols.mean() + 0.5]).max() < 1.5
    hand = renderer.project(env._mw._get_obs()[:3])  # the observation's hand position
    assert np.abs(hand - [rows.mean() + 0.5, cols.mean() + 0.5]).max() < 2.5
    behind = data.cam_xpos[renderer.camera_id] + data.cam_xmat[renderer.camera_id].reshape(3, 3)[:, 2]
    assert np.isnan(renderer.project(behind)).all()  # +z of the camera is behind it
    env.close()


def test_upright_is_a_rotation_of_the_raw_frame():
    env = make_metaworld_env("reach", image_size=64, seed=0)
    env.reset()
    ours = env.render_frame()
    raw = env._renderer._renderer.render()  # MuJoCo's frame in the camera's own orientation
    assert env._renderer.rotate180  # corner2 is rolled upside-down in Meta-World's XML
    np.testing.assert_array_equal(ours, raw[::-1, ::-1])
    env.close()


def test_same_state_renders_the_same_frame_twice():
    env = make_metaworld_env("door-open", image_size=64, seed=2)
    env.reset()
    a, b = env.render_frame(), env.render_frame()
    np.testing.assert_array_equal(a, b)
    env.close()


def test_frame_with_other_envs_alive_equals_frame_rendered_alone(tmp_path):
    alone = tmp_path / "alone.npy"
    subprocess.run([sys.executable, "-c", RENDER_ALONE, str(alone)], check=True, env=os.environ.copy())
    reference = np.load(alone)

    envs = [make_metaworld_env(t, image_size=64, seed=i) for i, t in enumerate(["door-open", "push", "drawer-open"])]
    for e in envs:
        e.reset()
        e.render_frame()
    env = make_metaworld_env("reach", image_size=64, seed=11)
    env.reset()
    others = [e.render_frame() for e in envs]
    np.testing.assert_array_equal(env.render_frame(), reference)
    for e, before in zip(envs, others):  # interleaved renders stay correct for the others too
        np.testing.assert_array_equal(e.render_frame(), before)
    for e in envs + [env]:
        e.close()


def test_closing_an_env_leaves_the_other_live_envs_frames_intact(tmp_path):
    """Closing (or garbage-collecting) an env after another was made must not touch the other's GL objects."""
    alone = tmp_path / "alone.npy"
    subprocess.run([sys.executable, "-c", RENDER_ALONE, str(alone)], check=True, env=os.environ.copy())
    reference = np.load(alone)
    old = make_metaworld_env("door-open", image_size=64, seed=0, camera="corner3")
    old.reset()
    old.render_frame()
    env = make_metaworld_env("reach", image_size=64, seed=11)
    env.reset()
    old.close()  # what `env = make_metaworld_env(...)` in a loop does to the previous env
    del old
    np.testing.assert_array_equal(env.render_frame(), reference)
    env.close()


def test_render_switches_change_the_frame():
    cheap = make_metaworld_env("reach", image_size=64, seed=0)
    fancy = make_metaworld_env("reach", image_size=64, seed=0,
                               render_config=RenderConfig(shadows=True, reflections=True, multisamples=4))
    assert cheap._renderer.config == RenderConfig(shadows=False, reflections=False, multisamples=0)
    cheap.reset(), fancy.reset()
    assert not np.array_equal(cheap.render_frame(), fancy.render_frame())
    cheap.close(), fancy.close()


def test_all_cameras_render():
    env = make_metaworld_env("reach", image_size=32, seed=0)
    env.reset()
    env.close()
    for cam in CAMERAS:
        e = make_metaworld_env("reach", camera=cam, image_size=32, seed=0)
        e.reset()
        assert e.render_frame().std() > 5
        e.close()


def test_missing_gl_backend_error_names_the_fix():
    code = "import rlaif; from rlaif.envs import make_metaworld_env; make_metaworld_env('reach')"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["RLAIF_GL"] = "glfw"  # needs an X display, which this machine has not
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode != 0
    assert "GLBackendError" in proc.stderr
    assert "apt-get install -y libosmesa6" in proc.stderr


@pytest.mark.parametrize("task", ["reach", "button-press"])  # a goal site / a moved body set at reset
def test_stored_sim_states_render_the_frames_the_env_showed(task):
    from rlaif.envs import StateRenderer

    env = make_metaworld_env(task, image_size=48, seed=3, sim_state=True)
    rollout = env.rollout(12)
    env.reset()  # another episode's layout: the states must carry their own
    assert rollout["next", "sim_state"].dtype == torch.float64
    renderer = StateRenderer(task, image_size=48)
    frames = renderer(rollout["next", "sim_state"][::3])
    assert frames.shape == (4, 3, 48, 48) and frames.dtype == torch.uint8
    assert torch.equal(frames, rollout["next", "pixels"][::3])
    other = StateRenderer("door-close", image_size=48)
    with pytest.raises(ValueError, match="another task"):
        other(rollout["next", "sim_state"][:1])
    other.close()
    renderer.close()
    env.close()


def test_crops_follow_the_centre_and_stay_inside_the_frame():
    from rlaif.utils.image import crop_around

    frames = torch.arange(2 * 3 * 10 * 12, dtype=torch.int32).reshape(2, 3, 10, 12)
    out = crop_around(frames, torch.tensor([[5.0, 6.0], [0.0, 100.0]]), 4)
    assert torch.equal(out[0], frames[0, :, 3:7, 4:8])  # centred on (5, 6)
    assert torch.equal(out[1], frames[1, :, 0:4, 8:12])  # off the corner: shifted back inside
    middle = crop_around(frames[:1], torch.tensor([[float("nan"), 1.0]]), 4)
    assert torch.equal(middle[0], frames[0, :, 3:7, 4:8])  # no centre: the frame's middle
    with pytest.raises(ValueError, match="crop size"):
        crop_around(frames, torch.zeros(2, 2), 11)


def test_one_camera_matrix_projects_every_task_without_rendering():
    from rlaif.envs import MetaWorldEnv, project_points

    reach = make_metaworld_env("reach", image_size=64, seed=0)
    reach.reset()
    matrix = reach.camera_matrix()
    hand = reach._mw.data.body("hand").xpos
    np.testing.assert_allclose(project_points(matrix, hand), reach._renderer.project(hand))
    other = MetaWorldEnv("door-close", from_pixels=False, seed=1)  # no renderer at all
    np.testing.assert_allclose(other.camera_matrix("corner2", 64), matrix)  # the camera is fixed in the world
    assert other.camera_matrix("corner2", 128)[0, 0] == pytest.approx(2 * matrix[0, 0])  # rows scale with the size
    reach.close()
    other.close()
