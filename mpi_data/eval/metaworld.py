"""Meta-World v3 for the downstream protocol: headless rendering, start positions, scripted demonstrations.

`MT1(task, seed)` makes 50 start positions (object and goal placements) per task. Demonstrations come from the
task's scripted policy (`metaworld.policies.ENV_POLICY_MAP`) on the first positions; policies are evaluated on the
last ones, so no evaluation episode starts where a demonstration did.

Rendering is offscreen: `headless()` sets `MUJOCO_GL=osmesa` and `PYOPENGL_PLATFORM=osmesa` (unless already set,
e.g. to `egl` on a GPU machine) before mujoco is imported; OSMesa needs Debian's `libosmesa6`. Whatever keeps a
frame from being rendered is raised as `RenderingUnavailable`, whose message names what to install.

Rendering quality `fast` (the default) turns off shadows and multisampling: software rendering then takes about
15 ms of CPU per 224x224 frame instead of about 110 ms; `full` keeps Meta-World's scene as it is.

Frames are uint8 RGB [H, W, 3], upright: MuJoCo renders the `corner*` cameras of Meta-World's scene rolled by
180 degrees (their up axis points down), so those frames are rotated back (a rotation, not a flip: a camera
image is never mirrored).

A demonstration is cached as one `.npz` per start position under
`CACHE/v{CACHE_VERSION}-metaworld{version}/{task}/seed{S}-{camera}-{size}-{quality}/pos{NN}.npz`, written
atomically, so every encoder evaluated with the same task, seed, camera, image size and rendering quality reuses
the same demonstrations. Each file carries what made it (`demo_key`: the task, seed, camera, size, quality, shift,
position and Meta-World's version) and its content's shapes, dtypes and sha256 (`content_digest`); a file whose
record does not match what is asked, or whose arrays do not match their record, is recorded again, and a warning
line says which and why (it is never used).
"""

from __future__ import annotations

import ctypes.util
import functools
import hashlib
import importlib.metadata
import io
import json
import logging
import os
import stat
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpi_data.errors import UserError, require
from mpi_data.eval.config import PAPER_TASKS, Quality, Shift
from mpi_data.io import write_bytes_atomic

logger = logging.getLogger(__name__)

MAX_STEPS = 500
"""Meta-World's episode length (`max_path_length`): the most steps a scripted demonstration may take."""
UPSIDE_DOWN = frozenset({"corner", "corner2", "corner3", "corner4"})
"""Cameras whose up axis points down in Meta-World's scene: their frames are rotated by 180 degrees."""
PROPRIO = 4
"""Proprioception: the first entries of the state, hand position (x, y, z) and gripper opening."""
CACHE_VERSION = 1
STATE_SIZE = 39
"""Meta-World's observation: hand, gripper, object poses, the previous step's, and the goal."""
ACTION_SIZE = 4

Action = np.ndarray
Act = Callable[[np.ndarray | None, np.ndarray], np.ndarray]
"""act(frames uint8 [K, H, W, 3] or None, states float32 [K, 39]) -> actions [K, 4]: a policy as `rollouts` calls
it, on the K episodes still running."""


class EvalError(UserError, ValueError):
    """An evaluation that cannot run as asked: an unknown task or camera, an encoder that does not load."""


class RenderingUnavailable(UserError):
    """Meta-World cannot run or cannot render a frame here; the message says what is missing."""


_CHOSEN_TOO_LATE = False  # mujoco was imported before any backend was chosen: it took its default (GLFW)


def headless() -> None:
    """Choose OSMesa offscreen rendering unless the environment chose a backend; call before mujoco is imported."""
    global _CHOSEN_TOO_LATE
    if "MUJOCO_GL" not in os.environ and "mujoco" in sys.modules:
        _CHOSEN_TOO_LATE = True
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


def import_metaworld() -> Any:
    """The `metaworld` module, imported after `headless()`: `RenderingUnavailable` without the OSMesa library,
    `MissingExtra` without the eval extra."""
    headless()
    if os.environ["MUJOCO_GL"] == "osmesa" and ctypes.util.find_library("OSMesa") is None:
        raise RenderingUnavailable("headless rendering cannot start: the OSMesa library (libOSMesa.so) is not "
                                   "installed; install Debian's libosmesa6 (apt-get install libosmesa6), or set "
                                   "MUJOCO_GL=egl on a machine with a GPU")
    # mujoco's osmesa and egl backends need PyOpenGL
    return require("eval", "metaworld", "metaworld.policies", "OpenGL", needed_by="the Meta-World evaluation")[0]


def metaworld_version() -> str:
    return importlib.metadata.version("metaworld")


def check_tasks(tasks: Iterable[str]) -> None:
    """Raise ValueError naming every task that is not a Meta-World v3 environment."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    unknown = [t for t in tasks if t not in ALL_V3_ENVIRONMENTS]
    if unknown:
        raise EvalError(f"unknown Meta-World task(s) {unknown}: use v3 names such as {', '.join(PAPER_TASKS)} "
                        f"(all {len(ALL_V3_ENVIRONMENTS)}: metaworld.env_dict.ALL_V3_ENVIRONMENTS)")
    unscripted = [t for t in tasks if t not in ENV_POLICY_MAP]
    if unscripted:
        raise EvalError(f"Meta-World task(s) {unscripted} have no scripted policy to demonstrate them")


def upright(frame: np.ndarray, camera: str) -> np.ndarray:
    """The rendered frame as a person holding the camera would see it (see the module docstring)."""
    return np.ascontiguousarray(frame[::-1, ::-1] if camera in UPSIDE_DOWN else frame)


class TaskWorld:
    """One Meta-World task at its MT1 start positions, rendering from `camera` at `size` x `size`.

    Frames come from a `mujoco.Renderer` of the task's own, which makes its GL context current at every render:
    several worlds may live in one process, one after the other or side by side. `twin()` makes another episode of
    the same task that draws with this world's renderer (see there).
    """

    def __init__(self, task: str, seed: int, camera: str, size: int, quality: Quality = "fast",
                 shift: Shift = "none") -> None:
        metaworld = import_metaworld()
        import mujoco

        self.task, self.camera, self.seed, self.shift, self.look = task, camera, seed, shift, None
        self.size, self.quality = size, quality
        bench = metaworld.MT1(task, seed=seed)
        self.positions = bench.train_tasks
        self.env = bench.train_classes[task]()
        model = self.env.model
        cameras = [model.camera(i).name for i in range(model.ncam)]
        if camera not in cameras:
            self.env.close()
            raise EvalError(f"camera {camera!r} is not in Meta-World's scene; its cameras are {cameras}")
        if quality == "fast":
            model.vis.quality.offsamples = 0
            model.light_castshadow[:] = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        try:
            self.renderer = mujoco.Renderer(model, size, size)
        except Exception as err:  # the GL backends raise many types; all mean the same to the user
            self.env.close()
            raise _unavailable(err) from err
        self._bench, self._owns_renderer = bench, True
        self.unstable = 0
        self.env.set_task(self.positions[0])
        self.env.reset()
        self.frame()  # fail here, with the reason, if rendering cannot start

    def twin(self) -> TaskWorld:
        """Another world of the same task and start positions, with a simulation of its own, drawn by this world's
        renderer: a renderer costs about 130 MB and 0.4 s to make (OSMesa's context and the model's meshes), a
        simulation about 25 MB and 0.1 s. The renderer reads everything that moves or was placed at reset (bodies,
        geoms, sites) from the simulation it draws, so a twin's frames are those of its own renderer
        (`tests/eval/test_metaworld.py` compares them). Close twins before the world they came from."""
        twin = object.__new__(TaskWorld)
        twin.task, twin.camera, twin.positions, twin._bench = self.task, self.camera, self.positions, self._bench
        twin.seed, twin.shift, twin.look, twin.unstable = self.seed, self.shift, None, 0
        twin.size, twin.quality = self.size, self.quality
        twin.env, twin.renderer, twin._owns_renderer = self._bench.train_classes[self.task](), self.renderer, False
        twin.env.set_task(self.positions[0])
        twin.env.reset()
        return twin

    def reset(self, position: int) -> np.ndarray:
        """Start the episode of `position`; with `shift` "appearance", its frames get the look of (seed, task,
        position) (`appearance`), else Meta-World's own until `look` is set."""
        self.env.set_task(self.positions[position])
        state, _ = self.env.reset()
        self.look, self.unstable = None, 0
        if self.shift == "appearance":
            from mpi_data.eval.appearance import STREAM_EVAL, draw_look

            self.look = draw_look(STREAM_EVAL, self.seed, self.task, position, state, self.env.model.nlight)
        return state.astype(np.float32)

    def step(self, action: Action) -> tuple[np.ndarray, bool]:
        """One control step; a step in which MuJoCo found the simulation unstable (NaN, Inf or huge values in
        qpos, qvel or qacc: it then resets the simulation, and its clock goes back) counts in `unstable`."""
        data = self.env.data
        before = data.time
        state, _, _, _, info = self.env.step(action)
        if data.time < before + 0.5 * self.env.model.opt.timestep * self.env.frame_skip:
            self.unstable += 1
        return state.astype(np.float32), bool(info["success"])

    def frame(self, data=None) -> np.ndarray:
        """The frame of the simulation now, or of `data` (a copy of this world's `MjData` taken earlier)."""
        try:
            self.renderer.update_scene(self.env.data if data is None else data, camera=self.camera)
            if self.look is not None:
                from mpi_data.eval.appearance import paint

                paint(self.renderer.scene, self.env.model, self.look)
            image = self.renderer.render()
        except Exception as err:
            raise _unavailable(err) from err
        return upright(image, self.camera)

    def close(self) -> None:
        if self._owns_renderer:
            # mujoco's Renderer.close frees the model's GL objects (textures, buffers) in whatever context is
            # current, which after another world's render is that world's: its objects, numbered alike, would be
            # deleted under it and its next frames drawn from freed objects. Free them in our own context.
            gl = getattr(self.renderer, "_gl_context", None)
            if gl is not None:
                gl.make_current()
            self.renderer.close()
        self.env.close()


def _unavailable(err: Exception) -> RenderingUnavailable:
    if _CHOSEN_TOO_LATE:
        return RenderingUnavailable(f"rendering a frame failed ({type(err).__name__}: {err}): mujoco was imported "
                                    "before mpi-data could choose headless rendering, so it took its windowed "
                                    "default; set MUJOCO_GL=osmesa (or egl) in the environment, or import mpi_data's "
                                    "evaluation before mujoco")
    require("eval", "OpenGL", needed_by="headless rendering")
    return RenderingUnavailable(f"rendering a frame failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                                f"({type(err).__name__}: {err}); headless rendering needs Debian's libosmesa6")


def rollouts(worlds: Sequence[TaskWorld], positions: Sequence[int], act: Act, horizon: int, frames: bool
             ) -> list[tuple[bool, int, int]]:
    """Run `act` from one start position per world, all episodes in lock step (one call of `act` per step for every
    episode still running, so an encoder sees them as one batch), each until success or `horizon` steps:
    (success, steps taken, unstable steps) per position. An episode whose simulation went unstable keeps running
    from MuJoCo's reset, and its outcome is kept."""
    if len(worlds) < len(positions):
        raise ValueError(f"{len(positions)} episodes need as many worlds, got {len(worlds)}")
    states = [world.reset(position) for world, position in zip(worlds, positions)]
    ended = [(False, horizon)] * len(positions)
    running = list(range(len(positions)))
    for step in range(1, horizon + 1):
        if not running:
            break
        seen = np.stack([worlds[i].frame() for i in running]) if frames else None
        actions = np.clip(act(seen, np.stack([states[i] for i in running])), -1.0, 1.0)
        still = []
        for i, action in zip(running, actions):
            states[i], success = worlds[i].step(action)
            if success:
                ended[i] = (True, step)
            else:
                still.append(i)
        running = still
    return [(won, steps, world.unstable) for (won, steps), world in zip(ended, worlds)]


@dataclass(frozen=True)
class Demo:
    """One scripted demonstration: step t shows `frames[t]` in `states[t]` and the policy took `actions[t]`."""

    position: int
    frames: np.ndarray    # uint8 [T, H, W, 3], upright
    states: np.ndarray    # float32 [T, 39]
    actions: np.ndarray   # float32 [T, 4], clipped to [-1, 1] as the environment applies them
    success: bool         # the scripted policy succeeded within MAX_STEPS (on the last step)

    @functools.cached_property
    def digest(self) -> str:
        """sha256 of its arrays, their shapes and dtypes (`content_digest`): what a cache made from it records."""
        return content_digest(frames=self.frames, states=self.states, actions=self.actions,
                              success=np.array(self.success))


def content_digest(**arrays: np.ndarray) -> str:
    """sha256 of named arrays: every name, dtype, shape and the bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def cache_record(key: str, **arrays: np.ndarray) -> str:
    """What a cached file keeps beside its arrays (as JSON): the producer's key, every array's shape and dtype, and
    their `content_digest`."""
    return json.dumps({"key": key, "shapes": {n: list(a.shape) for n, a in arrays.items()},
                       "dtypes": {n: a.dtype.str for n, a in arrays.items()}, "sha256": content_digest(**arrays)},
                      sort_keys=True)


def check_record(record: Any, key: str, **arrays: np.ndarray) -> str | None:
    """Why cached `arrays` do not match the record stored with them (or `key`, what is asked for), or None."""
    try:
        record = json.loads(str(record))
    except ValueError:
        return "its record is not JSON"
    if not isinstance(record, dict) or "key" not in record:
        return "it has no record of what made it"
    if record["key"] != key:
        return f"it was made for {str(record['key'])[:200]!r}, not {key!r}"
    for name, a in arrays.items():
        if record.get("shapes", {}).get(name) != list(a.shape) or record.get("dtypes", {}).get(name) != a.dtype.str:
            return f"its {name} are {a.dtype} {list(a.shape)}, not what its record says"
    if record.get("sha256") != content_digest(**arrays):
        return "its content does not match its checksum"
    return None


def scripted_demo(world: TaskWorld, position: int) -> Demo:
    """The task's scripted policy from `position` until success or MAX_STEPS, every step rendered."""
    from metaworld.policies import ENV_POLICY_MAP

    policy = ENV_POLICY_MAP[world.task]()
    frames, states, actions = [], [], []
    state, success = world.reset(position), False
    while not success and len(actions) < MAX_STEPS:
        with warnings.catch_warnings():  # "Constant(s) may be too high": the action is clipped just below
            warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
            action = policy.get_action(state)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        frames.append(world.frame())
        states.append(state)
        actions.append(action)
        state, success = world.step(action)
    return Demo(position, np.stack(frames), np.stack(states), np.stack(actions), success)


def cache_folder(cache: Path, task: str, seed: int, camera: str, size: int, quality: Quality,
                 shift: Shift = "none") -> Path:
    return (Path(cache) / f"v{CACHE_VERSION}-metaworld{metaworld_version()}" / task
            / (f"seed{seed}-{camera}-{size}-{quality}" + ("" if shift == "none" else f"-{shift}")))


def demo_key(world: TaskWorld, position: int) -> str:
    """What decides a demonstration: task, seed, camera, image size, quality, shift, position, Meta-World."""
    return (f"{world.task}/seed{world.seed}-{world.camera}-{world.size}-{world.quality}-{world.shift}"
            f"/pos{position:02d}/metaworld{metaworld_version()}")


def load_demos(world: TaskWorld, folder: Path, positions: Iterable[int],
               progress: Callable[[int, int], None] | None = None) -> tuple[list[Demo], int, int]:
    """The demonstrations of `positions`, from the cache `folder` or recorded (and cached there):
    (demos, how many were recorded, how many of those were in the cache but did not match; see the module
    docstring)."""
    positions = list(positions)
    demos, recorded, recomputed = [], 0, 0
    for i, position in enumerate(positions):
        path = folder / f"pos{position:02d}.npz"
        demo, stale = _read_demo(path, position, world)
        if demo is None:
            if stale is not None:
                logger.warning("cached demonstration %s of %s is recorded again: %s", path.name, world.task, stale)
                recomputed += 1
            demo = scripted_demo(world, position)
            _write_demo(path, demo, demo_key(world, position))
            recorded += 1
        demos.append(demo)
        if progress is not None:
            progress(i + 1, len(positions))
    return demos, recorded, recomputed


def _write_demo(path: Path, demo: Demo, key: str) -> None:
    arrays = {"frames": demo.frames, "states": demo.states, "actions": demo.actions, "success": np.array(demo.success)}
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays, record=np.array(cache_record(key, **arrays)))
    write_bytes_atomic(path, buf.getvalue())


def _read_demo(path: Path, position: int, world: TaskWorld) -> tuple[Demo | None, str | None]:
    """A cached demonstration, or (None, why it cannot be used) when it does not match what `world` records;
    (None, None) when there is none."""
    try:
        if not stat.S_ISREG(path.stat().st_mode):
            return None, "it is not a regular file"
    except FileNotFoundError:
        return None, None
    except OSError as err:
        return None, f"it cannot be read ({type(err).__name__})"
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in ("frames", "states", "actions", "success")}
            record = data["record"] if "record" in data.files else None
    except (OSError, ValueError, KeyError, EOFError) as err:
        return None, f"it is unreadable ({type(err).__name__})"
    if record is None:
        return None, "it has no record of what made it"
    frames, states, actions, success = (arrays[n] for n in ("frames", "states", "actions", "success"))
    steps = len(actions)
    expected = {"frames": ((steps, world.size, world.size, 3), np.uint8), "states": ((steps, STATE_SIZE), np.float32),
                "actions": ((steps, ACTION_SIZE), np.float32), "success": ((), np.bool_)}
    if not 1 <= steps <= MAX_STEPS or actions.ndim != 2:
        return None, f"it has {steps} actions (1 to {MAX_STEPS} are possible)"
    for name, (shape, dtype) in expected.items():
        if arrays[name].shape != shape or arrays[name].dtype != dtype:
            return None, (f"its {name} are {arrays[name].dtype} {list(arrays[name].shape)}, "
                          f"not {np.dtype(dtype)} {list(shape)}")
    why = check_record(record, demo_key(world, position), **arrays)
    if why is not None:
        return None, why
    if not (np.isfinite(states).all() and np.isfinite(actions).all() and np.abs(actions).max() <= 1.0):
        return None, "its states or actions are not finite, or its actions are outside [-1, 1]"
    return Demo(position, frames, states, actions, bool(success)), None
