"""Meta-World plumbing: upright frames (checked on rendered pixels), the demonstration cache, clear errors."""

from __future__ import annotations

import ctypes.util

import numpy as np
import pytest

from mpi_data.eval.metaworld import (RenderingUnavailable, TaskWorld, cache_folder, check_tasks, import_metaworld,
                                     load_demos)

TASK = "button-press-topdown-v3"


def _green_centroid(frame: np.ndarray) -> np.ndarray:
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    rows, cols = np.nonzero((g > 100) & (r < 80) & (b < 80))
    assert len(rows) > 20, "the painted body is not in the frame"
    return np.array([rows.mean(), cols.mean()])


@pytest.mark.parametrize("camera", ["corner", "corner3"])
def test_frames_are_upright_and_not_mirrored(metaworld, camera):
    """Paint the button's box green and move it: up in the world is up in the frame, the camera's right is right."""
    import mujoco

    world = TaskWorld(TASK, 0, camera, 224)
    try:
        model, data = world.env.model, world.env.data
        world.reset(0)
        box = model.body("box").id
        subtree = {box}
        for body in range(box + 1, model.nbody):  # bodies are stored parents first
            if model.body_parentid[body] in subtree:
                subtree.add(body)
        geoms = np.isin(model.geom_bodyid, sorted(subtree))
        model.geom_matid[geoms] = -1
        model.geom_rgba[geoms] = (0.0, 1.0, 0.0, 1.0)
        cam = model.camera(camera).id
        forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]          # MuJoCo cameras look along their -z axis
        right = np.cross(forward, [0.0, 0.0, 1.0])                  # an upright, unmirrored view's right
        right /= np.linalg.norm(right)

        def centroid(offset) -> np.ndarray:
            model.body_pos[box] += offset
            mujoco.mj_forward(model, data)
            c = _green_centroid(world.frame())
            model.body_pos[box] -= offset
            return c

        still = centroid(np.zeros(3))
        lifted = centroid(np.array([0.0, 0.0, 0.1]))
        shifted = centroid(0.1 * right)
        assert lifted[0] < still[0] - 3 and abs(lifted[1] - still[1]) < abs(lifted[0] - still[0])
        assert shifted[1] > still[1] + 3
    finally:
        world.close()


def test_demonstrations_are_cached_and_reused(metaworld, tmp_path):
    world = TaskWorld(TASK, 0, "corner", 64)
    try:
        folder = cache_folder(tmp_path, TASK, 0, "corner", 64, "fast")
        first, recorded = load_demos(world, folder, [0, 1])
        assert recorded == 2 and all(d.success for d in first)
        assert sorted(p.name for p in folder.iterdir()) == ["pos00.npz", "pos01.npz"]
        demo = first[0]
        assert demo.frames.shape == (len(demo.actions), 64, 64, 3) and demo.frames.dtype == np.uint8
        assert demo.states.shape == (len(demo.actions), 39) and np.abs(demo.actions).max() <= 1.0
        # the first frame is the start state: rendering it again from a reset gives the same pixels
        world.reset(0)
        assert np.array_equal(world.frame(), demo.frames[0])

        (folder / "pos01.npz").write_bytes(b"truncated")
        again, recorded = load_demos(world, folder, [0, 1])
        assert recorded == 1  # the unreadable one is recorded again, the other is read back
        for a, b in zip(first, again):
            assert np.array_equal(a.frames, b.frames) and np.array_equal(a.actions, b.actions)
    finally:
        world.close()


def test_missing_osmesa_is_named_with_its_package(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    with pytest.raises(RenderingUnavailable, match="apt-get install libosmesa6"):
        import_metaworld()


def test_unknown_tasks_and_cameras_are_named(metaworld):
    with pytest.raises(ValueError, match=r"\['press-the-button'\]"):
        check_tasks([TASK, "press-the-button"])
    with pytest.raises(ValueError, match="camera 'fisheye' is not in Meta-World's scene"):
        TaskWorld(TASK, 0, "fisheye", 32)


def test_worlds_render_one_after_the_other_and_side_by_side(metaworld):
    """Each world renders its own scene whatever other worlds were opened or closed before it."""
    first = TaskWorld(TASK, 0, "corner", 48)
    first.reset(0)
    reference = first.frame()
    first.close()
    other = TaskWorld("drawer-open-v3", 0, "corner", 48)
    again = TaskWorld(TASK, 0, "corner", 48)
    try:
        again.reset(0)
        other.reset(0)
        assert reference.std() > 10 and np.array_equal(again.frame(), reference)
        assert other.frame().std() > 10 and not np.array_equal(other.frame(), reference)
        assert np.array_equal(again.frame(), reference)
    finally:
        other.close()
        again.close()
