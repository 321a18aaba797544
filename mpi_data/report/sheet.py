"""Contact sheets: one row per sample, init | trans | final, every box drawn in its object type's colour."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from mpi_data.records import FRAME_SLOTS, TripletRecord

TYPE_COLORS = {  # RGB
    "left_hand": (0, 170, 255),
    "right_hand": (255, 140, 0),
    "object_of_change": (0, 220, 0),
    "tool": (230, 0, 230),
}
CAPTION_H = 22
PAD = 4


def _decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("image bytes do not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def draw_boxes(rgb: np.ndarray, boxes) -> np.ndarray:
    out = rgb.copy()
    for b in boxes:
        color = TYPE_COLORS.get(b.object_type, (255, 255, 255))
        p0 = (int(round(b.x0)), int(round(b.y0)))
        p1 = (int(round(b.x1)) - 1, int(round(b.y1)) - 1)
        cv2.rectangle(out, p0, p1, color, 2)
    return out


def contact_sheet(samples: Sequence[tuple[TripletRecord, dict[str, bytes]]], tile: int = 224) -> np.ndarray:
    """An RGB image: for each sample a row of its three frames (boxes drawn) and a line with id and caption."""
    if not samples:
        raise ValueError("no samples to draw")
    rows = []
    for rec, images in samples:
        tiles = []
        for slot in FRAME_SLOTS:
            img = draw_boxes(_decode(images[slot]), rec.frames()[slot].boxes)
            scale = tile / img.shape[0]
            img = cv2.resize(img, (max(1, round(img.shape[1] * scale)), tile), interpolation=cv2.INTER_AREA)
            cv2.putText(img, slot, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
            tiles.append(img)
        strip = np.concatenate([np.pad(t, ((0, 0), (0, PAD), (0, 0))) for t in tiles], axis=1)
        text = np.zeros((CAPTION_H, strip.shape[1], 3), np.uint8)
        caption = rec.text.caption or rec.text.noun_readable or ""
        cv2.putText(text, f"{rec.sample_id}: {caption}"[:110], (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([strip, text], axis=0))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, PAD), (0, width - r.shape[1]), (0, 0))) for r in rows]
    legend = np.zeros((CAPTION_H, width, 3), np.uint8)
    x = 4
    for name, color in TYPE_COLORS.items():
        cv2.putText(legend, name, (x, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
        x += 10 * len(name) + 16
    return np.concatenate([legend, *rows], axis=0)


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
