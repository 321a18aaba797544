"""A large, schema-exact v2 `fho_main.json` without videos, streamed to disk (for parse benchmarks).

Its rows have the shapes `annotations.py` writes, at its rates: keys present with `null` (`contact_frame`,
`critical_frames`, `structured_verb`, `state_transition`, `freeform_verb`, box nouns, `instance_number`, `rotation`),
`_pre_boxes` / `_post_boxes` that hold boxes, and `bbox` values that mix integers and floats.
"""

from __future__ import annotations

import json
import random
import uuid
from pathlib import Path

from mpi_data.synth import text as T
from mpi_data.synth.annotations import (
    P_CONTACT_NULL,
    P_CRITICAL_NULL,
    P_FLOAT_BOX,
    P_FREEFORM_NULL,
    P_INSTANCE_NULL,
    P_NOUN_NULL,
    P_SIDE_BOXES,
    P_VERB_NULL,
)

_W, _H, _FPS = 1920, 1080, 30
_TYPES = ("pre_45", "pre_30", "pre_15", "pre_frame", "contact_frame", "pnr_frame", "post_frame")
_POOL = 1024
_SETS = 256
# the first actions of every file show each sprinkled edge case once: action index -> kind code
_FORCED = {4: 0, 6: 25, 8: 50}


def _uid(rng: random.Random) -> str:
    return str(uuid.UUID(int=rng.getrandbits(128), version=4))


def _box(rng: random.Random, object_type: str, noun: str | None, freeform: str | None, instance: int,
         ) -> tuple[str, str]:
    """One box as real rows hold it, and the same box 7 px to the right (for `_pre_boxes` / `_post_boxes`)."""
    w = rng.randint(60, 420)
    h = rng.randint(60, 420)
    x = rng.randint(0, _W - w)
    y = rng.randint(0, _H - h)
    r = rng.random()
    if r < 0.01:
        x = -rng.randint(1, 6)
    elif r < 0.02:
        x = _W - w + rng.randint(1, 6)
    bx: dict[str, float] = {"x": x, "y": y, "width": w, "height": h}
    if rng.random() < 0.1:
        bx = {k: round(v + rng.random(), 2) for k, v in bx.items()}
    as_float = rng.random() < P_FLOAT_BOX
    written_noun, written_freeform = noun, freeform
    if noun is not None:  # objects and tools: one of the nouns is null now and then (hands: both, always)
        if rng.random() < P_NOUN_NULL:
            written_noun = None
        elif rng.random() < P_FREEFORM_NULL:
            written_freeform = None
    row = {
        "object_type": object_type,
        "structured_noun": written_noun,
        "freeform_noun": written_freeform,
        "instance_number": None if instance == 1 and rng.random() < P_INSTANCE_NULL else instance,
        "unsure_noun": False,
        "_structured_noun": noun,
        "_freeform_noun": freeform,
    }

    def dump(dx: float) -> str:
        values = {**bx, "x": bx["x"] + dx}
        return json.dumps({**row, "bbox": {k: float(v) if as_float or v % 1 else int(v) for k, v in values.items()}})

    return dump(0), dump(7)


def write_big_fho_main(path: Path, num_actions: int, seed: int = 0) -> None:
    """Stream a v2 `fho_main.json` with `num_actions` narrated actions to `path` (no videos, constant memory).

    About 100 actions per annotated interval, 2 to 4 intervals per video, 1920x1080 at 30 fps; every action has the
    full field set, 7 critical frames (contact_frame missing in ~5 %) with 2 to 5 boxes each. Sprinkled edge cases:
    rejected actions (~2 %, frames null), frames null with critical frames set (~1 %), exact duplicates (~0.5 %),
    boxes slightly outside the frame, fractional boxes, one redacted interval in ~50 (each of these appears within the
    first 10 actions and the first interval, so small files have them too). Redacted intervals hold no
    actions and are not counted in `num_actions`. About 8 KB per action (1M actions: ~8 GB, ~65 s of one core).
    """
    if num_actions < 0:
        raise ValueError("num_actions must be >= 0")
    rng = random.Random(f"mpi-synth-big/{seed}")
    hands = [_box(rng, "left_hand", None, None, 1) for _ in range(_POOL)] + [
        _box(rng, "right_hand", None, None, 1) for _ in range(_POOL)
    ]
    nars = [*T.PLAIN, T.OTHER_PERSON, T.UNSURE, T.WHITESPACE, T.MULTI]
    tools = [_box(rng, "tool", "knife_(knife,_machete)", "knife", 1) for _ in range(_POOL // 4)]
    box_sets = []
    for n in nars:
        objs = [_box(rng, "object_of_change", n.noun, n.freeform_noun, 1) for _ in range(_POOL // 8)]
        second = [_box(rng, "object_of_change", n.noun, n.freeform_noun, 2) for _ in range(_POOL // 32)]
        sets = []
        for _ in range(_SETS):
            k = rng.randint(2, 5)
            left = rng.random() < 0.5
            hi = rng.randrange(_POOL)
            boxes = [hands[hi if left else _POOL + hi], rng.choice(objs)]
            if k >= 3:
                boxes.append(hands[_POOL + rng.randrange(_POOL) if left else rng.randrange(_POOL)])
            if k >= 4:
                boxes.append(rng.choice(tools))
            if k >= 5:
                boxes.append(rng.choice(second))
            sets.append(tuple("[" + ", ".join(b[i] for b in boxes) + "]" for i in (0, 1)))
        box_sets.append(sets)
    nar_json = [(json.dumps(n.text), json.dumps(n.verb),
                 json.dumps(f"{n.freeform_noun}: before {n.freeform_verb} -> after {n.freeform_verb}")) for n in nars]
    reasons = [json.dumps(r) for r in T.REJECT_REASONS]

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    written = 0
    video_i = 0
    with open(tmp, "w", encoding="utf-8", buffering=1 << 22) as out:
        out.write('{"version": "2", "date": "2023-01-30", "description": "Synthetic Ego4D FHO main annotations '
                  '(mpi_data.synth, parse benchmark)", "metadata": {"seed": %d, "generator": "mpi_data.synth.big"}, '
                  '"videos": [' % seed)
        while written < num_actions or video_i == 0:
            video_uid = _uid(rng)
            n_iv = rng.randint(2, 4)
            intervals: list[str] = []
            frame = rng.randint(100, 3000)
            for iv_i in range(n_iv):
                clip_uid = _uid(rng)
                clip_start = frame + rng.randint(0, 200)
                if rng.random() < 0.02 or (video_i == 0 and iv_i == 0):
                    s = clip_start + 240
                    e = s + rng.randint(120, 2400)
                    intervals.append(_interval(rng, clip_uid, clip_start, s, e, True, []))
                    frame = e + 30
                    continue
                n_act = min(rng.randint(80, 120), num_actions - written)
                s = clip_start + rng.randint(30, 240)
                f = s + 60
                acts: list[str] = []
                prev = None
                for _ in range(n_act):
                    if prev is not None and (rng.random() < 0.005 or written + len(acts) == 2):
                        acts.append(prev)
                        continue
                    f += rng.randint(20, 70)
                    force = _FORCED.get(written + len(acts))
                    prev = _action(rng, f, clip_start, box_sets, nar_json, reasons, force)
                    acts.append(prev)
                written += len(acts)
                e = f + 200
                intervals.append(_interval(rng, clip_uid, clip_start, s, e, False, acts))
                frame = e + rng.randint(50, 500)
                if written >= num_actions:
                    break
            num_frames = frame + 300
            meta = (
                '{"video_start_pts": 0, "video_base_numerator": 1, "video_base_denominator": 30000, '
                f'"duration_sec": {num_frames / _FPS}, "num_frames": {num_frames}, "fps": 30.0, "width": {_W}, '
                f'"height": {_H}, "rotation": {"null" if video_i % 2 else 0}}}'
            )
            if video_i:
                out.write(", ")
            out.write(f'{{"video_uid": "{video_uid}", "video_metadata": {meta}, "annotated_intervals": [')
            out.write(", ".join(intervals))
            out.write("]}")
            video_i += 1
        out.write("]}\n")
    tmp.replace(path)


def _num(v: int | None, off: int = 0) -> str:
    return "null" if v is None else str(v - off)


def _interval(rng: random.Random, clip_uid: str, off: int, s: int, e: int, redacted: bool, acts: list[str]) -> str:
    end = e + 300
    return (
        f'{{"clip_id": "{rng.randint(1, 99999)}", "clip_uid": "{clip_uid}", "start_sec": {s / _FPS}, '
        f'"end_sec": {e / _FPS}, "start_frame": {s}, "end_frame": {e}, "clip_parent_start_sec": {off / _FPS}, '
        f'"clip_parent_end_sec": {end / _FPS}, "clip_parent_start_frame": {off}, "clip_parent_end_frame": {end}, '
        f'"redacted": {"true" if redacted else "false"}, "narrated_actions": [' + ", ".join(acts) + "]}"
    )


def _action(
    rng: random.Random, pre: int, off: int, box_sets: list[list[tuple[str, str]]], nar_json: list[tuple[str, str, str]],
    reasons: list[str], force: int | None = None,
) -> str:
    bits = rng.getrandbits(64)
    d1 = 10 + (bits & 31) % 31
    d2 = 10 + ((bits >> 5) & 31) % 31
    kind = (bits >> 10) & 1023 if force is None else force
    ni = ((bits >> 20) & 255) % len(nar_json)
    text, verb, state = nar_json[ni]
    pnr = pre + d1
    post = pnr + d2
    s = pnr - 120
    e = pnr + 120
    uid = str(uuid.UUID(int=rng.getrandbits(128), version=4))
    nuid = str(uuid.UUID(int=rng.getrandbits(128), version=4))
    rejected = kind < 20
    no_frames = 20 <= kind < 30
    crit = {"pre_45": pre - 45, "pre_30": pre - 30, "pre_15": pre - 15, "pre_frame": pre,
            "contact_frame": pre + max(1, d1 // 2), "pnr_frame": pnr, "post_frame": post}
    if 30 <= kind < 80:
        del crit["contact_frame"]
    nulls = rng.random()  # which of the nullable fields are null
    if rejected or nulls < P_VERB_NULL:
        verb = state = "null"
    if rejected:
        cf = ccf = fr = "null"
        reason = reasons[kind % len(reasons)]
        stage = '"loc"'
    else:
        written = dict(crit)
        if "contact_frame" in written and rng.random() < P_CONTACT_NULL:
            written["contact_frame"] = None
        cf = "{" + ", ".join([f'"{k}": {_num(v)}' for k, v in written.items()]) + "}"
        ccf = "{" + ", ".join([f'"{k}": {_num(v, off)}' for k, v in written.items()]) + "}"
        if not no_frames and 1 - nulls < P_CRITICAL_NULL:
            cf = ccf = "null"
        reason = "null"
        stage = '"post_period"'
        if no_frames:
            fr = "null"
            stage = '"critical_frame"'
        else:
            sets = box_sets[ni]
            fb = rng.getrandbits(64)
            parts = []
            for k, v in crit.items():
                boxes, shifted = sets[fb & 255]
                pre_boxes = shifted if rng.random() < P_SIDE_BOXES else "[]"
                post_boxes = shifted if rng.random() < P_SIDE_BOXES else "[]"
                parts.append(
                    f'{{"frame_number": {v}, "clip_frame_number": {v - off}, "frame_type": "{k}", '
                    f'"boxes": {boxes}, "_pre_boxes": {pre_boxes}, "_post_boxes": {post_boxes}}}'
                )
                fb >>= 8
            fr = "[" + ", ".join(parts) + "]"
    return (
        f'{{"warnings": [], "uid": "{uid}", "start_sec": {s / _FPS}, "end_sec": {e / _FPS}, "start_frame": {s}, '
        f'"end_frame": {e}, "is_valid_action": true, "is_partial": false, "clip_start_sec": {(s - off) / _FPS}, '
        f'"clip_end_sec": {(e - off) / _FPS}, "clip_start_frame": {s - off}, "clip_end_frame": {e - off}, '
        f'"narration_timestamp_sec": {pnr / _FPS}, "clip_narration_timestamp_sec": {(pnr - off) / _FPS}, '
        f'"narration_text": {text}, "narration_annotation_uid": "{nuid}", "structured_verb": {verb}, '
        f'"freeform_verb": null, "state_transition": {state}, "critical_frames": {cf}, '
        f'"clip_critical_frames": {ccf}, "frames": {fr}, "is_rejected": {"true" if rejected else "false"}, '
        f'"is_invalid_annotation": false, "reject_reason": {reason}, "stage": {stage}}}'
    )
