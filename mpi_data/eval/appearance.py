"""Unseen appearance for the evaluation (`eval metaworld --shift appearance`): the demonstrations stay clean, and
every evaluation episode is drawn with a look of its own.

A `Look` changes what the camera sees and nothing else:

- the lights: every light's diffuse and ambient intensity scaled by one factor (0.35 - 1.6), and each scene light
  turned to a direction of its own (still pointing down);
- the colours of the floor, the table and the walls (Meta-World's `basic_floor`, `table_wood` and `wall_metal`
  materials): each tinted by a colour of its own, which multiplies its texture;
- one distractor on the table, a box, sphere, cylinder or capsule of a random size and colour, placed at least
  12 cm (in x, y) from the task's object and the hand at the start.

It is painted into the renderer's scene after `mjv_updateScene` and before the frame is drawn (`paint`): the model
and the simulation are never touched, so the physics, the state and every action a state policy takes are those of
the clean episode, and the distractor has no body to collide with.

Each look is drawn from a stream keyed by (benchmark seed, task, start position) alone, so every row of a table
meets the same look at the same position (rows stay paired), a rerun draws it again exactly, and a BC seed does not
change it. The pre-training worlds of `synth-robot --appearance random` draw from a disjoint stream
(`STREAM_PRETRAIN`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

STREAM_EVAL = 0x5E1F
"""First word of the seed of every evaluation look."""
STREAM_PRETRAIN = 0x9E7A
"""First word of the seed of every pre-training look: never equal to an evaluation look's seed."""
SURFACES = ("basic_floor", "table_wood", "wall_metal")
"""Meta-World's materials of the floor, the table and the walls."""
SHAPES = ("box", "sphere", "cylinder", "capsule")
TABLE_X, TABLE_Y = (-0.35, 0.35), (0.4, 0.9)
"""Where on the table (metres, world frame; its top is at z = 0) a distractor may stand."""
CLEARANCE = 0.12
"""Least distance in x, y from a distractor to the task's object and to the hand at the start."""


@dataclass(frozen=True)
class Look:
    """One episode's appearance; see the module docstring."""

    light_scale: float
    light_dirs: tuple[tuple[float, float, float], ...]  # one unit vector per scene light (headlight excluded)
    tints: tuple[tuple[float, float, float], ...]       # one RGB per SURFACES entry
    shape: str
    size: tuple[float, float, float]
    rgb: tuple[float, float, float]
    position: tuple[float, float, float]


def draw_look(stream: int, seed: int, task: str, position: int, state: np.ndarray, lights: int) -> Look:
    """The look of (seed, task, position) in `stream`; `state` is the episode's start state (hand xyz at 0:3, the
    object's at 4:7), `lights` the model's number of scene lights."""
    rng = np.random.default_rng([stream, seed, zlib.crc32(task.encode()), position])
    scale = float(rng.uniform(0.35, 1.6))
    dirs = []
    for _ in range(lights):
        d = rng.normal(0.0, 1.0, 3)
        d[2] = -abs(d[2]) - 0.3  # from above
        dirs.append(tuple(float(v) for v in d / np.linalg.norm(d)))
    tints = tuple(tuple(float(v) for v in rng.uniform(0.25, 1.0, 3)) for _ in SURFACES)
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    radius, half_height = float(rng.uniform(0.02, 0.045)), float(rng.uniform(0.02, 0.05))
    size = {"box": (radius, float(rng.uniform(0.02, 0.045)), half_height), "sphere": (radius, radius, radius),
            "cylinder": (radius, half_height, 0.0), "capsule": (radius, half_height, 0.0)}[shape]
    rgb = _vivid(rng)
    keep_off = np.asarray([state[0:2], state[4:6]], dtype=np.float64)
    for _ in range(1000):
        xy = np.array([rng.uniform(*TABLE_X), rng.uniform(*TABLE_Y)])
        if np.min(np.linalg.norm(keep_off - xy, axis=1)) >= CLEARANCE:
            break
    rest = {"box": size[2], "sphere": size[0], "cylinder": size[1], "capsule": size[0] + size[1]}[shape]
    return Look(scale, tuple(dirs), tints, shape, size, rgb, (float(xy[0]), float(xy[1]), rest))


DEFAULT_SHARE = 0.2
"""Share of pre-training episodes (`synth-robot --appearance random`) that keep Meta-World's own look."""


def pretrain_look(seed: int, task: str, position: int, state: np.ndarray, lights: int) -> Look | None:
    """The look of a pre-training episode of the robot world (`STREAM_PRETRAIN`), or None for the default look,
    which about `DEFAULT_SHARE` of the episodes keep (drawn per episode from the same stream)."""
    keep = np.random.default_rng([STREAM_PRETRAIN, seed, zlib.crc32(task.encode()), position, 1]).random()
    if keep < DEFAULT_SHARE:
        return None
    return draw_look(STREAM_PRETRAIN, seed, task, position, state, lights)


def _vivid(rng: np.random.Generator) -> tuple[float, float, float]:
    """A saturated colour: a random hue at full saturation, value 0.6 - 1."""
    hue, value = rng.uniform(0, 6), rng.uniform(0.6, 1.0)
    x = 1 - abs(hue % 2 - 1)
    r, g, b = [(1, x, 0), (x, 1, 0), (0, 1, x), (0, x, 1), (x, 0, 1), (1, 0, x)][int(hue) % 6]
    return (float(r * value), float(g * value), float(b * value))


def paint(scene, model, look: Look) -> None:
    """Change the scene `mjv_updateScene` filled for `model` (a `mujoco.MjvScene`) to `look`, in place."""
    import mujoco

    scene_lights = iter(look.light_dirs)
    for i in range(scene.nlight):
        light = scene.lights[i]
        light.diffuse[:] = np.asarray(light.diffuse) * look.light_scale
        light.ambient[:] = np.asarray(light.ambient) * look.light_scale
        if not light.headlight:
            light.dir[:] = next(scene_lights, tuple(light.dir))
    tint = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name): rgb
            for name, rgb in zip(SURFACES, look.tints)}
    tint.pop(-1, None)  # a scene without that material
    for i in range(scene.ngeom):
        geom = scene.geoms[i]
        if geom.matid in tint:
            geom.rgba[:3] = np.asarray(geom.rgba[:3]) * tint[geom.matid]
    if scene.ngeom < scene.maxgeom:
        kind = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
                "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}[look.shape]
        mujoco.mjv_initGeom(scene.geoms[scene.ngeom], int(kind), np.asarray(look.size, np.float64),
                            np.asarray(look.position, np.float64), np.eye(3).ravel(),
                            np.asarray([*look.rgb, 1.0], np.float32))
        scene.ngeom += 1
