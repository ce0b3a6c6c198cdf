import os
import subprocess
import sys
import textwrap

import numpy as np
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


def _project_row(env, point):
    """Row of a world point in the env's upright frame (pinhole model of the camera)."""
    renderer = env._renderer
    data, model = env._mw.data, env._mw.model
    cid = renderer.camera_id
    rel = np.asarray(point) - data.cam_xpos[cid]
    cam = data.cam_xmat[cid].reshape(3, 3).T @ rel  # camera frame: x right, y up, looking along -z
    h = renderer.height
    f = 0.5 * h / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    raw_row = h / 2 - f * cam[1] / -cam[2]
    return h - 1 - raw_row if renderer.rotate180 else raw_row


@pytest.mark.parametrize("camera", ["corner", "corner2", "corner3", "corner4"])
def test_frames_are_upright(camera):
    env = make_metaworld_env("reach", camera=camera, image_size=64, seed=0)
    env.reset()
    table = np.array([0.0, 0.6, 0.0])
    above = table + np.array([0.0, 0.0, 0.5])
    # a point higher in the world appears higher (smaller row) in our frames
    assert _project_row(env, above) < _project_row(env, table)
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
