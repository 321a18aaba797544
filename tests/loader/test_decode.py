"""JPEG decoding into the batch: the same samples, order, targets, crops and pixels as the OpenCV path it replaced."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mpi_data.loader.dataset import (
    LoaderConfig,
    TripletLoader,
    TripletStream,
    _box_safe_square,
    _rng,
    _target_box,
    decode_rgb,
)
from mpi_data.records import Box, Frame, Geometry, Source, Text, TripletRecord
from mpi_data.shards.tables import write_records
from mpi_data.shards.writer import Sample, parquet_name, wds_name, write_parquet_shard, write_wds_shard
from tests.shards.helpers import index_of

# (image w, h, image_size): no crop (decoded straight into the batch), a crop, a crop and a resize
CASES = [(32, 32, 32), (48, 32, 32), (64, 40, 24)]


def _textured(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 1.5)


def build_jpeg(tmp_path, fmt: str, w: int, h: int, sizes=(7, 5, 9)):
    out = tmp_path / f"jpeg-{fmt}-{w}x{h}"
    rng = np.random.default_rng(w * h)
    shards, records, images_of, i = [], [], {}, 0
    for k, n in enumerate(sizes):
        samples = []
        for _ in range(n):
            images, frames = {}, {}
            for slot in ("init", "trans", "final"):
                images[slot] = cv2.imencode(".jpg", _textured(rng, w, h), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                x0, y0 = int(rng.integers(0, w - 12)), int(rng.integers(0, h - 12))
                box = Box(object_type="object_of_change", x0=x0, y0=y0, x1=x0 + 10, y1=y0 + 8)
                frames[slot] = Frame(video_frame=i, clip_frame=i, boxes=[box] if slot != "init" else [])
            rec = TripletRecord(
                sample_id=f"v2_j{i:04d}", split="train",
                source=Source(dataset="ego4d-fho-v2", annotation_file="a.json", video_uid="v", clip_uid="c",
                              action_uid=f"j{i}", videos="clips", video_file="v2/clips/c.mp4", clip_offset=0,
                              fps=30.0, width=w, height=h),
                **frames, text=Text(caption=f"caption {i}", caption_source="human"),
                geometry=Geometry(crop=(0, 0, w, h), size=(w, h)),
            )
            samples.append(Sample(rec, images))
            images_of[rec.sample_id] = images
            records.append(rec)
            i += 1
        write = write_parquet_shard if fmt == "parquet" else write_wds_shard
        shards.append(write(out, (parquet_name("train", k, len(sizes)) if fmt == "parquet" else wds_name("train", k)),
                            "train", samples))
    write_records(out / "manifest.parquet", TripletRecord, records)
    (out / "index.json").write_text(json.dumps(index_of(shards)))
    return out, {r.sample_id: r.model_dump(mode="json") for r in records}, images_of


def _before(raw: dict, images: dict, cfg: LoaderConfig, epoch: int) -> dict:
    """The per-sample transform as it was before decoding moved into the batch: OpenCV decodes each image, the
    crop is cut from the decoded array and resized, the box taken relative to the crop."""
    rng = _rng(cfg.seed, epoch, raw["sample_id"])
    alpha = rng.random() < cfg.p
    seen, target = ("final", "trans") if alpha else ("trans", "final")
    decoded = {s: cv2.imdecode(np.frombuffer(images[s], np.uint8), cv2.IMREAD_COLOR_RGB)
               for s in ("init", seen, target)}
    h, w = decoded["init"].shape[:2]
    x0 = y0 = 0
    side = w
    if w != h:
        boxes = [b for b in (_target_box(raw[seen]), _target_box(raw[target])) if b]
        x0, y0, side = _box_safe_square(w, h, boxes, rng)
    size = cfg.image_size

    def prep(img):
        img = img[y0:y0 + side, x0:x0 + side]
        return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA) if side != size else img

    b = _target_box(raw[target])
    bx0, by0 = np.clip(b[0] - x0, 0, side), np.clip(b[1] - y0, 0, side)
    bx1, by1 = np.clip(b[2] - x0, 0, side), np.clip(b[3] - y0, 0, side)
    return {"inputs": np.stack([prep(decoded["init"]), prep(decoded[seen])]), "target": prep(decoded[target]),
            "box": ((bx0 + bx1) / 2 / side, (by0 + by1) / 2 / side, (bx1 - bx0) / side, (by1 - by0) / side)}


# Written by the loader before decoding moved into the batch (OpenCV decode, then crop and copy), for the builds
# below (seed 21, batch 4, shuffle buffer 6): sample numbers in the order they came, and each one's target slot.
BEFORE = {
    0: ([12, 15, 14, 17, 20, 0, 1, 13, 16, 2, 6, 19, 18, 7, 10, 3, 9, 8, 11, 4, 5],
        [2, 2, 1, 1, 1, 1, 1, 2, 2, 2, 1, 1, 2, 2, 1, 2, 1, 2, 1, 2, 2]),
    1: ([2, 0, 5, 3, 9, 10, 7, 12, 1, 14, 6, 8, 16, 17, 4, 13, 15, 19, 20, 11, 18],
        [1, 2, 1, 1, 1, 1, 1, 2, 1, 2, 1, 1, 2, 1, 1, 1, 2, 1, 2, 2, 1]),
}
DECODER_TOLERANCE = 2  # grey levels; simplejpeg and OpenCV both use libjpeg-turbo's exact DCT: measured 0 here


@pytest.mark.parametrize("fmt", ["parquet", "wds"])
@pytest.mark.parametrize(("w", "h", "size"), CASES)
def test_same_samples_order_crops_and_pixels_as_before(tmp_path, fmt, w, h, size):
    out, records, images = build_jpeg(tmp_path, fmt, w, h)
    cfg = LoaderConfig(batch_size=4, shuffle_buffer=6, image_size=size)
    loader = TripletLoader(TripletStream(out, "train", cfg))
    for epoch, (order, slots) in BEFORE.items():
        loader.set_epoch(epoch)
        batches = list(loader)
        assert [int(s[4:]) for b in batches for s in b["sample_id"]] == order
        assert [int(t) for b in batches for t in b["target_slot"]] == slots
        for b in batches:
            assert b["inputs"].shape[1:] == (2, 3, size, size) and b["target"].shape[1:] == (3, size, size)
            for k, sid in enumerate(b["sample_id"]):
                raw = records[sid]
                want = _before(raw, images[sid], cfg, epoch)
                assert tuple(b["box"][k].tolist()) == pytest.approx(want["box"], abs=1e-6)  # float32 of the same crop
                got_in = b["inputs"][k].permute(0, 2, 3, 1).numpy().astype(int)
                got_t = b["target"][k].permute(1, 2, 0).numpy().astype(int)
                assert np.abs(got_in - want["inputs"]).max() <= DECODER_TOLERANCE
                assert np.abs(got_t - want["target"]).max() <= DECODER_TOLERANCE


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()


def test_jpeg_decodes_straight_into_the_given_array_when_it_fits():
    img = _textured(np.random.default_rng(1), 24, 16)
    data = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
    reference = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    dst = np.zeros((16, 24, 3), np.uint8)
    got = decode_rgb(data, (24, 16), dst)
    assert np.shares_memory(got, dst) and np.abs(dst.astype(int) - reference).max() <= DECODER_TOLERANCE
    other = np.zeros((16, 24, 3), np.uint8)
    got = decode_rgb(data, (16, 16), other)  # not the size it should be: a fresh array, for the size check to see
    assert got.shape == (16, 24, 3) and not np.shares_memory(got, other) and not other.any()


def test_what_simplejpeg_cannot_decode_goes_to_opencv(monkeypatch):
    import simplejpeg

    img = _textured(np.random.default_rng(2), 64, 48)
    assert np.array_equal(decode_rgb(_png(img)), img)  # not a JPEG at all
    data = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
    reference = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)

    def refuse(*args, **kwargs):
        raise ValueError("Unsupported color conversion request")

    monkeypatch.setattr(simplejpeg, "decode_jpeg", refuse)  # a JPEG simplejpeg does not support
    assert np.array_equal(decode_rgb(data), reference)
    monkeypatch.undo()
    assert decode_rgb(data[: len(data) * 2 // 3]) is None and decode_rgb(b"") is None  # cut short: neither decodes
