"""The robot-interaction world, checked on pixels: MuJoCo's own segmentation render says where the gripper and the
object are, independently of the boxes' projection; the stored frames of an ingested build are compared with the
frames the simulator rendered."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from mpi_data.engines import EngineConfig
from mpi_data.eval.config import PAPER_TASKS
from mpi_data.ingest import ingest
from mpi_data.ingest.config import IngestConfig, Recipe
from mpi_data.shards.validate import validate
from mpi_data.synth.robot import TASKS, RobotWorldConfig, subtree_geoms, visible, write_robot_world
from tests.test_ingest import decode, samples_of

TASKS_TRIED = ("door-open-v3", "push-v3")
# the world (the module's fixture) is rendered once per run: its tests go to one pytest worker
pytestmark = [pytest.mark.xdist_group("robot-world"), pytest.mark.long]


@pytest.fixture(scope="module")
def world(metaworld, tmp_path_factory):
    """A robot world of two tasks x two episodes, with the segmentation masks and the frames the simulator
    rendered at every step."""
    import mujoco

    root = tmp_path_factory.mktemp("robot") / "root"
    cfg = RobotWorldConfig(root=root, tasks=TASKS_TRIED, episodes=2)
    seen: dict[tuple[str, int], dict[int, dict]] = {}

    def observe(task, position, frame, w):
        model = w.env.model
        if not hasattr(w, "_masks_of"):
            hand = set(visible(model, subtree_geoms(model, model.body("hand").id)))
            obj = set(visible(model, subtree_geoms(model, model.body(TASKS[task].body).id)))
            w._masks_of = (hand, obj)
        hand, obj = w._masks_of
        w.renderer.update_scene(w.env.data, camera=cfg.camera)
        w.renderer.enable_segmentation_rendering()
        seg = w.renderer.render()[::-1, ::-1]  # the corner camera's frames are rotated upright
        w.renderer.disable_segmentation_rendering()
        w.renderer.enable_depth_rendering()
        depth = w.renderer.render()[::-1, ::-1].copy()
        w.renderer.disable_depth_rendering()
        ids = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)
        fovy = model.cam_fovy[model.camera(cfg.camera).id]
        seen.setdefault((task, position), {})[frame] = {
            "hand": np.isin(ids, list(hand)), "object": np.isin(ids, list(obj)), "rgb": w.frame(),
            "points": _points(depth, fovy)}

    truth = json.loads(write_robot_world(cfg, observer=observe).read_text())
    return root, truth, seen


def _bbox(mask: np.ndarray) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(mask)
    return xs.min(), ys.min(), xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()


def _inside(mask: np.ndarray, box) -> float:
    x, y, w, h = box
    ys, xs = np.nonzero(mask)
    return float(np.mean((xs >= x - 1) & (xs < x + w + 1) & (ys >= y - 1) & (ys < y + h + 1)))


def _points(depth: np.ndarray, fovy: float) -> np.ndarray:
    """The depth image back-projected: the camera-frame 3D point (metres) each pixel shows, [H, W, 3]. (The image
    is rotated by 180 degrees, which rotates every point alike and keeps their distances.)"""
    h, w = depth.shape
    f = 0.5 * h / np.tan(np.deg2rad(fovy) / 2)
    v, u = np.mgrid[0:h, 0:w] + 0.5
    return np.stack([(u - w / 2) * depth / f, -(v - h / 2) * depth / f, -depth], axis=-1)


def _distance(masks: dict) -> float:
    """Metres between the nearest visible points of the gripper and the object, from the rendered depth."""
    a, b = masks["points"][masks["hand"]], masks["points"][masks["object"]]
    a, b = a[:: max(1, len(a) // 1500)], b[:: max(1, len(b) // 1500)]
    return float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min())


def test_the_tasks_are_none_of_the_evaluation_tasks():
    assert not set(TASKS) & set(PAPER_TASKS)
    with pytest.raises(ValueError, match="not in the robot world"):
        RobotWorldConfig(root="r", tasks=("drawer-open-v3",))


def test_every_episode_touches_its_object_and_is_written(world):
    root, truth, _ = world
    episodes = truth["episodes"]
    assert len(episodes) == 4 and all(e["keyframes"] for e in episodes)
    for e in episodes:
        k = e["keyframes"]
        assert k["pre_frame"] < k["pnr_frame"] == e["contact"] < k["post_frame"] < e["num_frames"]
        assert (root / "v2" / "clips" / f"{e['clip_uid']}.mp4").is_file()


def test_boxes_sit_on_the_gripper_and_the_object(world):
    _, truth, seen = world
    for e in truth["episodes"]:
        for kind, frame in e["keyframes"].items():
            masks = seen[(e["task"], e["position"])][frame]
            for part in ("hand", "object"):
                box, mask = e["boxes"][kind][part], masks[part]
                assert mask.sum() > 20, (e["task"], kind, part)
                assert _inside(mask, box) > 0.98, (e["task"], kind, part, box, _bbox(mask))
                mx, my, mw, mh = _bbox(mask)
                assert box[2] * box[3] < 4 * mw * mh, (e["task"], kind, part, box, _bbox(mask))


def test_contact_happens_at_pnr_frame_on_pixels(world):
    _, truth, seen = world
    for e in truth["episodes"]:
        masks = seen[(e["task"], e["position"])]
        k = e["keyframes"]
        at = {kind: _distance(masks[f]) for kind, f in k.items()}
        assert at["pnr_frame"] < 0.02, (e["task"], e["position"], at)
        assert at["pre_frame"] > 2 * at["pnr_frame"], (e["task"], e["position"], at)


def test_ingest_stores_the_annotated_frames_and_validates(world, tmp_path):
    root, truth, seen = world
    out = tmp_path / "out"
    result = ingest(Recipe(ingest=IngestConfig(root=root, val_fraction=0.25)), out, engine=EngineConfig(workers=1))
    assert result.accepted == 4 and result.rejected == 0
    assert validate(out).ok
    by_clip = {e["clip_uid"]: e for e in truth["episodes"]}
    slots = {"init": "pre_frame", "trans": "pnr_frame", "final": "post_frame"}
    for record, images in samples_of(out, "parquet"):
        e = by_clip[record.source.clip_uid]
        frames = seen[(e["task"], e["position"])]
        assert record.text.narration == f"#C C {TASKS[e['task']].verbs} the {TASKS[e['task']].noun}"
        for slot, kind in slots.items():
            stored = decode(images[slot]).astype(np.float32)
            frame = e["keyframes"][kind]
            err = np.abs(stored - frames[frame]["rgb"]).mean()
            other = frame + (3 if frame + 3 in frames else -3)  # three steps away: the robot has moved
            assert err < 4.0 and err < np.abs(stored - frames[other]["rgb"]).mean(), (slot, err)


def test_cli_writes_a_root_ingest_reads(metaworld, tmp_path):
    res = CliRunner().invoke(app, ["synth-robot", str(tmp_path / "root"), "--tasks", "button-press-v3",
                                   "--episodes", "1"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, ["ingest", str(tmp_path / "root"), str(tmp_path / "out")])
    assert res.exit_code == 0 and "accepted 1 + rejected 0: ok" in " ".join(res.output.split()), res.output
    res = CliRunner().invoke(app, ["synth-robot", str(tmp_path / "r2"), "--tasks", "hammer-v3"])
    assert res.exit_code == 1 and res.output.startswith("error: tasks: task(s) ['hammer-v3'] are not in the robot")


def test_random_looks_change_the_pixels_and_nothing_the_annotations_hold(metaworld, tmp_path):
    """`appearance="random"`: the same episodes (contacts, keyframes, boxes) as with Meta-World's look; the frames
    of each episode drawn with a look differ from the default ones at every step, those that kept the default are
    the same pixels, and about a fifth keep it."""
    from mpi_data.eval.appearance import pretrain_look

    truths, frames = {}, {}
    for appearance in ("default", "random"):
        seen = frames.setdefault(appearance, {})

        def observe(task, position, frame, w, seen=seen):
            seen.setdefault(position, []).append(w.frame())

        cfg = RobotWorldConfig(root=tmp_path / appearance, tasks=("door-open-v3",), episodes=3, size=64,
                               appearance=appearance)  # seed 0: position 1 keeps the default look, 0 and 2 not
        truths[appearance] = json.loads(write_robot_world(cfg, observer=observe).read_text())
    default, looked = truths["default"]["episodes"], truths["random"]["episodes"]
    drop = ("look",)
    assert [{k: v for k, v in e.items() if k not in drop} for e in looked] == \
        [{k: v for k, v in e.items() if k not in drop} for e in default]
    assert {e["look"] for e in default} == {"default"}
    assert [e["look"] for e in looked] == ["random", "default", "random"]
    for e in looked:
        a, b = np.stack(frames["default"][e["position"]]), np.stack(frames["random"][e["position"]])
        differs = np.abs(a.astype(int) - b).reshape(len(a), -1).mean(axis=1)
        if e["look"] == "random":
            assert differs.min() > 3, e["position"]
        else:
            assert differs.max() == 0, e["position"]
    share = np.mean([pretrain_look(0, "push-v3", p, np.zeros(39), 3) is None for p in range(50)])
    assert 0.08 <= share <= 0.35


def test_keyframes_render_gives_the_frames_of_a_full_render(metaworld, tmp_path):
    """`render="keyframes"`: the same episode (boxes, contact, success), its pre, pnr and post frame the very pixels
    a full render gives (random looks included), every other frame a repeat of the last one rendered; ingest then
    stores frames as close to the rendered keyframes as a full render's build does."""
    from mpi_data.eval.metaworld import TaskWorld
    from mpi_data.synth.robot import keyframes, record_episode

    cfgs = {r: RobotWorldConfig(root=tmp_path / r, tasks=("door-open-v3",), episodes=1, appearance="random",
                                render=r) for r in ("every", "keyframes")}  # seed 0, position 0: a random look
    world = TaskWorld("door-open-v3", 0, "corner", 224)
    try:
        eps = {r: record_episode(world, "door-open-v3", 0, cfg) for r, cfg in cfgs.items()}
    finally:
        world.close()
    full, held = eps["every"], eps["keyframes"]
    assert held.looked and (held.contact, held.success, held.hand_boxes, held.object_boxes) == \
        (full.contact, full.success, full.hand_boxes, full.object_boxes)
    frames = keyframes(held, 15)
    assert frames == keyframes(full, 15) and len(held.frames) == len(full.frames)
    steps = sorted(frames.values())
    for k in range(len(full.frames)):
        shown = max([s for s in steps if s <= k], default=steps[0])
        assert np.array_equal(held.frames[k], full.frames[shown]), k
    assert not np.array_equal(full.frames[steps[0]], full.frames[steps[1]])

    truths, errors = {}, {}
    slots = {"init": "pre_frame", "trans": "pnr_frame", "final": "post_frame"}
    for r, cfg in cfgs.items():
        truths[r] = json.loads(write_robot_world(cfg).read_text())
        assert ("repeats the last one rendered" in (cfg.root / "README.md").read_text()) == (r == "keyframes")
        out = tmp_path / f"{r}-out"
        ingest(Recipe(ingest=IngestConfig(root=cfg.root, val_fraction=0.0)), out, engine=EngineConfig(workers=1))
        [(_, images)] = samples_of(out, "parquet")
        errors[r] = {slot: np.abs(decode(images[slot]).astype(np.float32) - full.frames[frames[kind]]).mean()
                     for slot, kind in slots.items()}
    assert truths["every"]["episodes"] == truths["keyframes"]["episodes"]
    for slot in slots:
        assert errors["keyframes"][slot] < 4.0 and errors["keyframes"][slot] < errors["every"][slot] + 0.5, errors


def test_episodes_past_fifty_start_from_the_next_mt1_seed(metaworld, tmp_path, monkeypatch):
    """Episode e starts from position e % 50 of MT1 seed `seed` + e // 50 (here with 2 positions per seed)."""
    import mpi_data.eval.config as config
    from mpi_data.eval.metaworld import TaskWorld

    monkeypatch.setattr(config, "POSITIONS", 2)
    starts = []
    cfg = RobotWorldConfig(root=tmp_path / "r", tasks=("push-v3",), episodes=3, size=64, seed=4,
                           render="keyframes")
    truth = json.loads(write_robot_world(cfg, observer=lambda t, p, f, w: f == 0 and starts.append(
        w.env.data.qpos.copy())).read_text())
    assert [(e["position"], e["mt1_seed"], e["start"]) for e in truth["episodes"]] == [(0, 4, 0), (1, 4, 1), (2, 5, 0)]
    assert len({e["clip_uid"] for e in truth["episodes"]}) == 3
    for seed, position, qpos in ((4, 0, starts[0]), (5, 0, starts[2])):
        world = TaskWorld("push-v3", seed, "corner", 64)
        try:
            world.reset(position)
            assert np.array_equal(world.env.data.qpos, qpos), (seed, position)
        finally:
            world.close()
    assert not np.array_equal(starts[0], starts[2])
