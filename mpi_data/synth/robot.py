"""A robot-interaction world in Ego4D format: Meta-World v3 scripted episodes as clips and FHO v2 annotations.

`write_robot_world(RobotWorldConfig(root=...))` renders, for every task of `cfg.tasks` and each of `cfg.episodes`
MT1 start positions (episode e: start position e % 50 of MT1 seed `cfg.seed` + e // 50), one episode of the task's
scripted policy with seeded Gaussian noise on its actions (for variety), from the evaluation's camera, and writes a
root that `ingest` reads as it reads Ego4D:

- `v2/clips/<clip uid>.mp4`: the episode, one frame per control step (frame k shows the scene after k steps);
- `v2/annotations/fho_main.json`: one video, clip and interval per episode, holding one narrated action:
  - `pnr_frame`: the first step at which MuJoCo's contact list holds a contact between a geom of the gripper
    (the `hand` body and everything under it) and a geom of the task's object (`TASKS`: the body, and everything
    under it) - found from the physics, not from the policy's phases;
  - `pre_frame`: `cfg.pre_steps` steps before it (at least frame 0); `post_frame`: the step the task reports
    success, or the last one;
  - boxes at those three frames: the gripper as `right_hand`, the object as `object_of_change`, each the image
    rectangle of its visible geoms' bounding boxes projected through the camera;
  - the narration `#C C <verb>s the <noun>` with the structured verb and noun;
- `ego4d.json` (the videos' metadata) and `robot_truth.json`: per episode the contact, success and keyframe steps,
  the boxes and its look, for tests;
- `README.md`: what the root holds, and which frames were rendered.

With `render = "keyframes"` only each clip's pre, pnr and post frame are rendered, from copies of the simulation
taken at those steps, and every other frame repeats the last one rendered (the first, before it): the frames
`ingest` reads are those of `render = "every"`, for the CPU of the physics instead of a render per step (about 50 ms
of a software render against 2 ms of physics and 2 ms for the copy).

With `appearance = "random"` about four episodes in five are drawn with a random look of their own (lights, floor,
table and wall colours, a distractor on the table: `eval.appearance.pretrain_look`, from a stream disjoint from the
evaluation's), the rest with Meta-World's own. The look is painted into the renderer's scene only, so the physics,
the contact, the keyframes and the boxes are those of the same episode with the default look (the distractor is not
annotated: it has no body, and it stands at least 12 cm from the object and the gripper's start).

An episode in which the gripper never touches the object is not written, and is counted as such in the truth file:
it holds no interaction. Tasks are Meta-World's MT50 minus the evaluation's five (`PAPER_TASKS`), so what an
encoder learns here is tested on tasks it never saw. Same config, same annotation and truth bytes; the episodes are
simulated and rendered the same on the same MuJoCo build.
"""

from __future__ import annotations

import copy
import hashlib
import json
import uuid
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpi_data.errors import UserError
from mpi_data.synth.config import TASKS, RobotWorldConfig

FPS = 30
TRUTH_FILE = "robot_truth.json"


@dataclass
class Episode:
    task: str
    position: int  # the episode's index e (its MT1 start: position e % 50 of seed + e // 50)
    frames: list[np.ndarray]  # uint8 RGB [H, W, 3], upright; frame k after k steps (held ones repeat one rendered)
    hand_boxes: list[tuple[float, float, float, float]]  # (x, y, w, h) per frame, pixels of the upright frame
    object_boxes: list[tuple[float, float, float, float]]
    contact: int | None  # first frame with a gripper-object contact
    success: int | None  # first frame at which the task reports success
    looked: bool = False  # drawn with a random look (`appearance`), not Meta-World's own


def _uid(*parts: object) -> str:
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return str(uuid.UUID(bytes=digest[:16], version=4))


def subtree_geoms(model, body: int) -> list[int]:
    """Every geom of `body` and of the bodies under it."""
    under = set()
    for b in range(model.nbody):
        p = b
        while True:
            if p == body:
                under.add(b)
                break
            if p == 0:
                break
            p = int(model.body_parentid[p])
    return [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in under]


def visible(model, geoms: list[int]) -> list[int]:
    """The geoms the renderer draws (groups 0-2, not transparent); all of them when none is."""
    shown = [g for g in geoms if model.geom_group[g] < 3 and model.geom_rgba[g][3] > 0]
    return shown or geoms


def project_box(model, data, camera: int, geoms: list[int], size: int, upside_down: bool
                ) -> tuple[float, float, float, float]:
    """The image rectangle (x, y, w, h) of the geoms' local bounding boxes seen from `camera`, clipped to the frame.

    Pinhole projection with MuJoCo's camera convention (the camera looks along its -z axis, y up, vertical field of
    view `cam_fovy`); `upside_down` rotates the result by 180 degrees as `eval.metaworld.upright` rotates the frame.
    """
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    corners = []
    for g in geoms:
        center, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        local = center + signs * half
        corners.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    pts = np.concatenate(corners)
    rot = data.cam_xmat[camera].reshape(3, 3)
    cam = (pts - data.cam_xpos[camera]) @ rot  # coordinates along the camera's x, y, z axes
    depth = np.maximum(-cam[:, 2], 1e-6)
    f = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[camera]) / 2)
    u = size / 2 + f * cam[:, 0] / depth
    v = size / 2 - f * cam[:, 1] / depth
    if upside_down:
        u, v = size - u, size - v
    x0, x1 = np.clip([u.min(), u.max()], 0, size)
    y0, y1 = np.clip([v.min(), v.max()], 0, size)
    return float(x0), float(y0), float(x1 - x0), float(y1 - y0)


def in_contact(data, a: set[int], b: set[int]) -> bool:
    """Whether MuJoCo's contact list holds a contact between a geom of `a` and one of `b`."""
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if (g1 in a and g2 in b) or (g1 in b and g2 in a):
            return True
    return False


Observer = Callable[[str, int, int, object], None]
"""observer(task, position, frame, world): called with the world in the state frame `frame` shows."""


def record_episode(world, task: str, position: int, cfg: RobotWorldConfig, observer: Observer | None = None
                   ) -> Episode:
    """One noisy scripted episode of `task`, the episode of index `position` (`world` is MT1's seed `cfg.seed` +
    position // 50 and the episode starts from its start position position % 50), rendered as `cfg.render` says,
    with the boxes and the first contact of each frame's physics; `observer` sees the world at every frame (tests
    render masks there)."""
    from metaworld.policies import ENV_POLICY_MAP

    from mpi_data.eval.config import POSITIONS
    from mpi_data.eval.metaworld import MAX_STEPS, UPSIDE_DOWN

    model, data = world.env.model, world.env.data
    camera = model.camera(cfg.camera).id
    hand = subtree_geoms(model, model.body("hand").id)
    obj = subtree_geoms(model, model.body(TASKS[task].body).id)
    hand_set, obj_set = set(hand), set(obj)
    hand_shown, obj_shown = visible(model, hand), visible(model, obj)
    flip = cfg.camera in UPSIDE_DOWN
    rng = np.random.default_rng([cfg.seed, position, int(hashlib.sha256(task.encode()).hexdigest()[:8], 16)])
    policy = ENV_POLICY_MAP[task]()
    state = world.reset(position % POSITIONS)
    if cfg.appearance == "random":
        from mpi_data.eval.appearance import pretrain_look

        world.look = pretrain_look(cfg.seed, task, position, state, model.nlight)
    ep = Episode(task, position, [], [], [], None, None, world.look is not None)
    every = cfg.render == "every"
    recent: deque = deque(maxlen=cfg.pre_steps + 1)  # keyframes: (step, copy of the simulation) of the last steps
    kept: dict[int, object] = {}  # keyframes: the copies to render, by step

    def observe(step: int) -> None:
        if every:
            ep.frames.append(world.frame())
        else:
            recent.append((step, copy.copy(data)))
        ep.hand_boxes.append(project_box(model, data, camera, hand_shown, cfg.size, flip))
        ep.object_boxes.append(project_box(model, data, camera, obj_shown, cfg.size, flip))
        if ep.contact is None and in_contact(data, hand_set, obj_set):
            ep.contact = step
            if not every:
                kept.update((s, d) for s, d in recent if s in (max(0, step - cfg.pre_steps), step))
        if observer is not None:
            observer(task, position, step, world)

    observe(0)
    last = MAX_STEPS
    for step in range(1, MAX_STEPS + 1):
        with warnings.catch_warnings():  # "Constant(s) may be too high": the action is clipped just below
            warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
            action = policy.get_action(state)
        action = np.clip(action + rng.normal(0.0, cfg.noise, 4), -1.0, 1.0).astype(np.float32)
        state, success = world.step(action)
        observe(step)
        if success and ep.success is None:
            ep.success = step
            last = min(MAX_STEPS, step + cfg.tail_steps)
            if not every:
                kept[step] = recent[-1][1]
        if step >= last:
            break
    if not every:
        kept[step] = recent[-1][1]
        ep.frames = _held_frames(world, kept, step + 1, keyframes(ep, cfg.pre_steps))
    return ep


def _held_frames(world, kept: dict[int, object], n: int, frames: dict[str, int] | None) -> list[np.ndarray]:
    """`n` frames: the keyframes rendered from their copies of the simulation, every other frame the last one
    rendered before it (the first one, before any); an episode without keyframes is not written, so its frames are
    its last step held."""
    steps = sorted(set(frames.values())) if frames is not None else [n - 1]
    images = {s: world.frame(kept[s]) for s in steps}
    held, current = [], images[steps[0]]
    for k in range(n):
        current = images.get(k, current)
        held.append(current)
    return held


def keyframes(ep: Episode, pre_steps: int) -> dict[str, int] | None:
    """pre, pnr and post frame of an episode; None when it holds no interaction (no contact, or nothing after)."""
    if ep.contact is None or ep.contact < 1:
        return None
    post = ep.success if ep.success is not None and ep.success > ep.contact else len(ep.hand_boxes) - 1
    if post <= ep.contact:
        return None
    return {"pre_frame": max(0, ep.contact - pre_steps), "pnr_frame": ep.contact, "post_frame": post}


def _box_json(object_type: str, box: tuple[float, float, float, float], noun: str | None) -> dict:
    x, y, w, h = (round(v, 2) for v in box)
    return {"object_type": object_type, "structured_noun": noun, "freeform_noun": noun, "instance_number": 1,
            "unsure_noun": False, "bbox": {"x": x, "y": y, "width": w, "height": h}}


def _action_json(uid: str, ep: Episode, frames: dict[str, int]) -> dict:
    spec = TASKS[ep.task]
    n = len(ep.frames)
    return {
        "uid": uid, "start_sec": 0.0, "end_sec": n / FPS, "start_frame": 0, "end_frame": n,
        "is_valid_action": True, "is_partial": False,
        "clip_start_sec": 0.0, "clip_end_sec": n / FPS, "clip_start_frame": 0, "clip_end_frame": n,
        "narration_timestamp_sec": frames["pnr_frame"] / FPS,
        "clip_narration_timestamp_sec": frames["pnr_frame"] / FPS,
        "narration_text": f"#C C {spec.verbs} the {spec.noun}",
        "narration_annotation_uid": _uid(uid, "narration"),
        "structured_verb": spec.verb, "freeform_verb": spec.verb,
        "state_transition": None,
        "critical_frames": dict(frames), "clip_critical_frames": dict(frames),
        "frames": [
            {"frame_number": f, "clip_frame_number": f, "frame_type": kind,
             "boxes": [_box_json("right_hand", ep.hand_boxes[f], None),
                       _box_json("object_of_change", ep.object_boxes[f], spec.noun)]}
            for kind, f in frames.items()
        ],
        "is_rejected": False, "is_invalid_annotation": False, "reject_reason": None, "stage": None,
    }


def _metadata(n: int, size: int) -> dict:
    return {"video_start_pts": 0, "video_base_numerator": 1, "video_base_denominator": FPS, "duration_sec": n / FPS,
            "num_frames": n, "fps": float(FPS), "width": size, "height": size, "rotation": 0}


class _Frames:
    """The episode's RGB frames as the H.264 encoder of `synth.render` takes them (yuv420p planes, BT.601)."""

    def __init__(self, frames: list[np.ndarray]):
        self.frames = frames
        self.H, self.W = frames[0].shape[:2]

    def frame(self, k: int) -> np.ndarray:
        import av

        return av.VideoFrame.from_ndarray(self.frames[k], format="rgb24").reformat(format="yuv420p").to_ndarray()


Progress = Callable[[str, int, int], None]


def write_robot_world(cfg: RobotWorldConfig, progress: Progress | None = None, observer: Observer | None = None
                      ) -> Path:
    """Record and write the root (see the module docstring); returns the path of its truth file."""
    from mpi_data.eval.config import POSITIONS
    from mpi_data.eval.metaworld import TaskWorld
    from mpi_data.io import write_bytes_atomic, write_json_atomic
    from mpi_data.synth.render import encode

    root = Path(cfg.root)
    videos, clips, truth = [], [], []
    total, done = len(cfg.tasks) * cfg.episodes, 0
    if progress:
        progress("episodes", 0, total)
    for task, block in ((t, b) for t in cfg.tasks for b in range(0, cfg.episodes, POSITIONS)):
        world = TaskWorld(task, cfg.seed + block // POSITIONS, cfg.camera, cfg.size)
        try:
            for position in range(block, min(cfg.episodes, block + POSITIONS)):
                ep = record_episode(world, task, position, cfg, observer)
                frames = keyframes(ep, cfg.pre_steps)
                uid = _uid(cfg.seed, task, position)
                truth.append({"task": task, "position": position, "mt1_seed": world.seed,
                              "start": position % POSITIONS, "clip_uid": uid, "contact": ep.contact,
                              "success": ep.success, "num_frames": len(ep.frames), "keyframes": frames,
                              "look": "random" if ep.looked else "default",
                              "boxes": None if frames is None else {
                                  kind: {"hand": ep.hand_boxes[f], "object": ep.object_boxes[f]}
                                  for kind, f in frames.items()}})
                if frames is not None:
                    clip = root / "v2" / "clips" / f"{uid}.mp4"
                    clip.parent.mkdir(parents=True, exist_ok=True)
                    encode(clip, _Frames(ep.frames), 0, len(ep.frames), fps=FPS, gop=60, bframes=0,
                           preset="veryfast", crf=18)
                    n = len(ep.frames)
                    videos.append({"video_uid": uid, "video_metadata": _metadata(n, cfg.size),
                                   "annotated_intervals": [{
                                       "clip_id": len(clips), "clip_uid": uid, "start_sec": 0.0,
                                       "end_sec": n / FPS, "start_frame": 0, "end_frame": n,
                                       "clip_parent_start_sec": 0.0, "clip_parent_end_sec": n / FPS,
                                       "clip_parent_start_frame": 0, "clip_parent_end_frame": n, "redacted": False,
                                       "narrated_actions": [_action_json(_uid(uid, "action"), ep, frames)]}]})
                    clips.append({"clip_uid": uid, "clip_id": len(clips), "video_uid": uid, "video_start_sec": 0.0,
                                  "video_end_sec": n / FPS, "video_start_frame": 0, "video_end_frame": n,
                                  "clip_metadata": {"fps": float(FPS), "num_frames": n, "width": cfg.size,
                                                    "height": cfg.size}})
                done += 1
                if progress:
                    progress("episodes", done, total)
        finally:
            world.close()
    if not videos:
        raise UserError(f"no episode of {list(cfg.tasks)} holds a gripper-object contact: nothing to write")
    settings = cfg.model_dump(mode="json", exclude={"root"})
    main = {"version": "2", "description": "Meta-World robot-interaction world (mpi_data.synth.robot)",
            "metadata": {"generator": "mpi_data.synth.robot", **settings}, "videos": videos}
    write_bytes_atomic(root / "v2" / "annotations" / "fho_main.json", (json.dumps(main) + "\n").encode())
    write_bytes_atomic(root / "ego4d.json", (json.dumps({
        "version": "v2", "description": "Meta-World robot-interaction world (mpi_data.synth.robot)",
        "videos": [{"video_uid": v["video_uid"], "duration_sec": v["video_metadata"]["duration_sec"],
                    "video_metadata": {**v["video_metadata"], "video_codec": "h264"}} for v in videos],
        "clips": clips}) + "\n").encode())
    write_json_atomic(root / TRUTH_FILE, {"config": settings, "episodes": truth})
    write_bytes_atomic(root / "README.md", _readme(cfg, len(videos)).encode())
    return root / TRUTH_FILE


def _readme(cfg: RobotWorldConfig, clips: int) -> str:
    frames = ("Every frame of a clip is rendered." if cfg.render == "every" else
              "Only each clip's pre, pnr and post frame (its `critical_frames`) are rendered; every other frame "
              "repeats the last one rendered before it (the clip's first rendered frame, before any). The frames "
              "that `mpi-data ingest` reads are those a full render gives; the clips are not for watching.")
    return (f"# Meta-World robot-interaction world\n\nWritten by `mpi-data synth-robot` (mpi_data.synth.robot): "
            f"{clips} clips of {len(cfg.tasks)} task(s) x {cfg.episodes} noisy scripted episode(s), at "
            f"{cfg.size}x{cfg.size} from camera `{cfg.camera}`, {cfg.appearance} looks, in the layout of the Ego4D "
            f"CLI (`v2/clips/`, `v2/annotations/fho_main.json`, `ego4d.json`). `{TRUTH_FILE}` holds each episode's "
            f"physics: contact, success, keyframes and boxes.\n\n{frames}\n")
