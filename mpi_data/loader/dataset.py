"""A streaming torch dataset over our shards, and a loader that resumes mid-epoch exactly.

Per sample (see `make_sample`): alpha ~ Bernoulli(p) picks the target. alpha = 0: inputs [init, trans], target final;
alpha = 1: inputs [init, final], target trans. The box is the target frame's object_of_change box (or the seen
frame's, for the `seen` ablation) as normalised (cx, cy, w, h). Images stay uint8 [3, H, W]: normalisation happens on
the device, inside the model. Shards holding uncropped frames get a random square crop that keeps the target boxes.
Each batch's arrays are allocated once and every image is written into its row: JPEGs (simplejpeg; OpenCV for
what it cannot decode) are decoded straight into it when no crop or resize is needed.

Every random choice is a function of (seed, epoch, sample_id) or (seed, epoch, consumer), never of a global RNG, so a
run repeats exactly and a resumed run yields exactly the remaining samples.

Nothing is trusted that the index does not vouch for: each shard is read once, hashed while read, and used only when
its size and sha256 match index.json and its sample count matches the entry; each image must decode at the size its
record gives. A mismatch is a `CorruptShard` naming the shard and the sample. With `on_corrupt="stop"` (the default)
it stops the run; with `"skip"` the sample (or the whole shard) is left out of its batch, logged, and reported in the
batch's `corrupt` list, which `TripletLoader.corrupt` collects. Batches are cut by stream position, so skipping never
moves a later sample into another batch; a batch all of whose samples were skipped is not yielded.
"""

from __future__ import annotations

import hashlib
import logging
import random
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import simplejpeg
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from mpi_data.loader.config import LoaderConfig
from mpi_data.loader.plan import consumer_sizes, epoch_pieces, list_shards, sample_ids, select_rows
from mpi_data.shards.index import CorruptShard
from mpi_data.shards.read import checked_image, read_rows

log = logging.getLogger(__name__)

SLOT_INDEX = {"init": 0, "trans": 1, "final": 2}
RECORD_COLUMNS = ["sample_id", "init", "trans", "final", "text", "geometry"]


def _rng(*parts: object) -> random.Random:
    return random.Random(hashlib.sha256(":".join(map(str, parts)).encode()).digest())


# ---- reading ---------------------------------------------------------------------------------------------------------

def _shuffled(items: Iterator[dict], buffer: int, rng: random.Random) -> Iterator[dict]:
    """Reservoir-style buffer shuffle with a seeded RNG."""
    buf: list[dict] = []
    for item in items:
        buf.append(item)
        if len(buf) >= buffer:
            j = rng.randrange(len(buf))
            buf[j], buf[-1] = buf[-1], buf[j]
            yield buf.pop()
    rng.shuffle(buf)
    yield from buf


# ---- per-sample transform ----------------------------------------------------------------------------------------------

_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV >= 4.10 decodes straight to RGB


def _cv2_rgb(data: bytes) -> np.ndarray | None:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), _RGB if _RGB is not None else cv2.IMREAD_COLOR)
    return img if img is None or _RGB is not None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_rgb(data: bytes, size: tuple[int, int] | None = None, out: np.ndarray | None = None) -> np.ndarray | None:
    """An encoded image as RGB uint8 [H, W, 3], or None when it does not decode.

    JPEGs go through simplejpeg (libjpeg-turbo, the same pixels as OpenCV's decoder, faster); when its header says
    the image is `size` (w, h) and `out` has that shape, the pixels are written straight into `out`. Anything
    simplejpeg cannot decode (PNG, an unsupported or broken JPEG) goes to OpenCV.
    """
    if not data:
        return None
    if data[:2] == b"\xff\xd8":
        try:
            h, w = simplejpeg.decode_jpeg_header(data)[:2]
            direct = out is not None and size == (w, h) and out.shape == (h, w, 3)
            return simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out if direct else None)
        except ValueError:
            pass
    return _cv2_rgb(data)


def _decode_checked(raw: dict, slot: str, out: np.ndarray | None = None) -> np.ndarray:
    """An image of a sample, decoded (into `out` when it fits); `CorruptShard` when it does not decode or is not the
    size its record gives."""
    size = tuple(raw["geometry"]["size"])
    img = decode_rgb(raw["images"][slot], size, out)
    return checked_image(img, size, f"{raw['shard']}: sample {raw['sample_id']} {slot}")


def _target_box(frame: dict) -> tuple[float, float, float, float] | None:
    boxes = [b for b in frame["boxes"] if b["object_type"] == "object_of_change"]
    if not boxes:
        return None
    b = max(boxes, key=lambda b: (b["x1"] - b["x0"]) * (b["y1"] - b["y0"]))
    return b["x0"], b["y0"], b["x1"], b["y1"]


def _box_safe_square(w: int, h: int, boxes: list[tuple], rng: random.Random) -> tuple[int, int, int]:
    """(x0, y0, side) of a random square crop of side min(w, h) that keeps the union of `boxes` when it can."""
    side = min(w, h)
    if not boxes:
        return rng.randint(0, w - side), rng.randint(0, h - side), side
    ux0, uy0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
    ux1, uy1 = max(b[2] for b in boxes), max(b[3] for b in boxes)

    def pick(lo_edge: float, hi_edge: float, extent: int) -> int:
        lo, hi = max(0, int(np.ceil(hi_edge)) - side), min(extent - side, int(lo_edge))
        if lo > hi:  # the boxes are wider than the crop: centre on them
            return int(np.clip(round((lo_edge + hi_edge) / 2 - side / 2), 0, extent - side))
        return rng.randint(lo, hi)

    return pick(ux0, ux1, w), pick(uy0, uy1, h), side


def make_sample(raw: dict, cfg: LoaderConfig, epoch: int, out: tuple[np.ndarray, ...] | None = None) -> dict:
    """One raw shard row (as `read_rows` yields it, naming its shard) -> model inputs (uint8 images, target,
    slots, box, caption); `CorruptShard` for an image that does not decode or is not the size its record gives.

    `out` is (input 0, input 1, target), each [S, S, 3] uint8 with S = image_size, usually rows of the batch arrays:
    the images are written there (decoded straight into them when no crop or resize is needed).
    """
    rng = _rng(cfg.seed, epoch, raw["sample_id"])
    alpha = rng.random() < cfg.p
    seen, target = ("final", "trans") if alpha else ("trans", "final")
    w, h = raw["geometry"]["size"]  # every image is checked to be this size
    x0 = y0 = 0
    side = w
    if w != h:
        boxes = [b for b in (_target_box(raw[seen]), _target_box(raw[target])) if b]
        x0, y0, side = _box_safe_square(w, h, boxes, rng)
    size = cfg.image_size
    if out is None:
        out = tuple(np.empty((size, size, 3), np.uint8) for _ in range(3))
    direct = w == h == size

    for slot, dst in zip(("init", seen, target), out, strict=True):
        img = _decode_checked(raw, slot, dst if direct else None)
        if img is dst:
            continue
        img = img[y0:y0 + side, x0:x0 + side]
        if side != size:
            cv2.resize(img, (size, size), dst=dst, interpolation=cv2.INTER_AREA)
        else:
            dst[...] = img

    box_frame = raw[target] if cfg.det_target == "unseen" else raw[seen]
    b = _target_box(box_frame)
    if b is None:
        raise ValueError(f"{raw['sample_id']}: no object_of_change box in the {cfg.det_target} frame")
    bx0, by0 = np.clip(b[0] - x0, 0, side), np.clip(b[1] - y0, 0, side)
    bx1, by1 = np.clip(b[2] - x0, 0, side), np.clip(b[3] - y0, 0, side)
    box = ((bx0 + bx1) / 2 / side, (by0 + by1) / 2 / side, (bx1 - bx0) / side, (by1 - by0) / side)
    text = raw["text"]
    caption = {"active": text.get("caption"), "human": text.get("human_caption"),
               "auto": text.get("auto_caption")}[cfg.caption_source]
    if caption is None and cfg.caption_source == "auto":
        raise ValueError(f"{raw['sample_id']} has no auto caption: label the build with `mpi-data autolabel` "
                         "(with --fraction matching data_fraction), or use caption_source active/human")
    return {
        "sample_id": raw["sample_id"],
        "inputs": out[:2],  # HWC uint8; the batch is [B, 2, 3, H, W]
        "target": out[2],
        "seen_slot": SLOT_INDEX[seen],
        "target_slot": SLOT_INDEX[target],
        "box": box,
        "caption": caption or "",
    }


class _Batch:
    """Batch arrays allocated once per batch; each sample's images are written into its row, never copied again."""

    def __init__(self, batch_size: int, size: int):
        self.inputs = np.empty((batch_size, 2, size, size, 3), np.uint8)
        self.target = np.empty((batch_size, size, size, 3), np.uint8)
        self.samples: list[dict] = []

    def rows(self) -> tuple[np.ndarray, ...]:
        """Where the next sample's (input 0, input 1, target) go."""
        i = len(self.samples)
        return self.inputs[i, 0], self.inputs[i, 1], self.target[i]

    def collate(self, tokenizer: Callable | None, max_len: int) -> dict:
        """The batch as tensors, channels-first views of the batch arrays."""
        n, samples = len(self.samples), self.samples
        batch = {
            "sample_id": [s["sample_id"] for s in samples],
            "inputs": torch.from_numpy(self.inputs[:n]).permute(0, 1, 4, 2, 3),
            "target": torch.from_numpy(self.target[:n]).permute(0, 3, 1, 2),
            "seen_slot": torch.tensor([s["seen_slot"] for s in samples], dtype=torch.long),
            "target_slot": torch.tensor([s["target_slot"] for s in samples], dtype=torch.long),
            "box": torch.tensor([s["box"] for s in samples], dtype=torch.float32),
            "caption": [s["caption"] for s in samples],
        }
        if tokenizer is not None:
            tok = tokenizer(batch["caption"], padding="max_length", truncation=True, max_length=max_len,
                            return_tensors="pt")
            batch["input_ids"] = tok["input_ids"].long()
            batch["attention_mask"] = tok["attention_mask"].long()
        return batch


# ---- the dataset ---------------------------------------------------------------------------------------------------------

class TripletStream(IterableDataset):
    """Batches of one split for one DDP rank; DataLoader workers split the rank's share further.

    Worker `w` reads the share of role `roles[w]` and passes over its first `skip[role]` batches without decoding;
    `TripletLoader` sets both on resume so that the resumed batches come in the original order.
    """

    def __init__(self, out, split: str, cfg: LoaderConfig, tokenizer: Callable | None = None, rank: int = 0,
                 world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.cfg, self.split, self.tokenizer = cfg, split, tokenizer
        self.rank, self.world_size = rank, world_size
        self.shards = list_shards(out, split, cfg.format)
        ids = sample_ids(out, split) if cfg.data_fraction < 1 else None
        self.rows = select_rows(self.shards, ids, cfg.data_fraction, cfg.subset_seed)
        self.epoch = 0
        self.num_workers = 1  # set by TripletLoader before workers start
        self.roles: list[int] = [0]
        self.skip: dict[int, int] = {}

    def consumers(self) -> int:
        return self.world_size * max(1, self.num_workers)

    def worker_batches(self) -> list[int]:
        """Batches each of this rank's workers yields in an epoch."""
        sizes = consumer_sizes(self.rows, self.consumers())
        mine = sizes[self.rank * max(1, self.num_workers):(self.rank + 1) * max(1, self.num_workers)]
        bs = self.cfg.batch_size
        return [n // bs if self.cfg.drop_last else -(-n // bs) for n in mine]

    def __len__(self) -> int:
        return sum(self.worker_batches())

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        wid = info.id if info is not None else 0
        workers = max(1, self.num_workers)
        if info is not None and info.num_workers != workers:
            raise RuntimeError(f"dataset prepared for {workers} workers, DataLoader has {info.num_workers}")
        role = self.roles[wid] if wid < len(self.roles) else wid
        consumer = self.rank * workers + role
        bs = self.cfg.batch_size
        pieces = epoch_pieces(self.rows, self.cfg.seed, self.epoch, self.consumers(),
                              bs if self.cfg.drop_last else None)[consumer]
        corrupt: list[str] = []  # skipped since the last yielded batch
        raw = (row for p in pieces for row in self._read_or_skip(p, corrupt))
        stream = _shuffled(raw, self.cfg.shuffle_buffer, _rng(self.cfg.seed, self.epoch, "shuffle", consumer))
        to_skip = self.skip.get(role, 0) * bs
        size = self.cfg.image_size
        batch = _Batch(bs, size)
        rows = 0
        for i, row in enumerate(stream):
            if i < to_skip:
                continue
            rows += 1
            try:
                batch.samples.append(make_sample(row, self.cfg, self.epoch, batch.rows()))
            except CorruptShard as e:
                self._corrupt(e, corrupt)
            if rows == bs:
                if batch.samples:
                    yield self._collate(batch, corrupt)
                    batch = _Batch(bs, size)
                rows = 0
        if batch.samples and not self.cfg.drop_last:
            yield self._collate(batch, corrupt)
        elif corrupt:  # skipped after the last batch: still reported
            yield {"sample_id": [], "corrupt": corrupt}

    def _collate(self, batch: _Batch, corrupt: list[str]) -> dict:
        out = batch.collate(self.tokenizer, self.cfg.text_max_len)
        out["corrupt"] = corrupt[:]
        corrupt.clear()
        return out

    def _corrupt(self, e: CorruptShard, corrupt: list[str], samples: int = 1) -> None:
        if self.cfg.on_corrupt == "stop":
            raise e
        message = f"{e} ({samples} samples skipped)" if samples > 1 else str(e)
        log.warning("skipped: %s", message)
        corrupt.extend([message] * samples)

    def _read_or_skip(self, piece, corrupt: list[str]) -> Iterator[dict]:
        """The piece's rows; a shard that fails its checks has the piece's remaining rows skipped (or stops)."""
        done = 0
        try:
            shard = self.shards[piece.shard]
            for row in read_rows(shard.out, shard.entry, piece.rows, RECORD_COLUMNS):
                done += 1
                yield row
        except CorruptShard as e:
            self._corrupt(e, corrupt, len(piece.rows) - done)


def batch_order(counts: list[int]) -> list[int]:
    """Which worker each batch of an epoch comes from, for a DataLoader over an IterableDataset.

    The DataLoader asks its workers in turn and drops a worker once it is exhausted, so the order is round-robin
    over the workers that still have batches.
    """
    return [w for r in range(max(counts, default=0)) for w, c in enumerate(counts) if c > r]


def resume_plan(counts: list[int], consumed: int) -> tuple[list[int], dict[int, int]]:
    """(roles, skip) that make a fresh DataLoader continue an epoch after `consumed` batches, in the same order.

    Worker `w` plays role `roles[w]`: roles are ordered by where their next batch falls in the original order, so the
    new DataLoader's round-robin meets them in that order; `skip[role]` batches of each role were already consumed.
    """
    order = batch_order(counts)
    if consumed > len(order):
        raise ValueError(f"only {len(order)} batches in an epoch, the state says {consumed} were consumed")
    skip = {w: 0 for w in range(len(counts))}
    for w in order[:consumed]:
        skip[w] += 1
    first: dict[int, int] = {}
    for i, w in enumerate(order[consumed:]):
        first.setdefault(w, i)
    roles = sorted(range(len(counts)), key=lambda w: (first.get(w, len(order)), w))
    return roles, skip


class TripletLoader:
    """A DataLoader over a `TripletStream` with `state_dict` / `load_state_dict` for an exact mid-epoch resume."""

    def __init__(self, dataset: TripletStream, num_workers: int = 0, prefetch_factor: int = 2):
        self.dataset, self.num_workers, self.prefetch_factor = dataset, num_workers, prefetch_factor
        dataset.num_workers = max(1, num_workers)
        self.epoch = 0
        self.consumed = 0
        self.corrupt: list[str] = []  # one line per sample skipped (on_corrupt="skip"), over this loader's life

    def set_epoch(self, epoch: int) -> None:
        if epoch != self.epoch:
            self.epoch, self.consumed = epoch, 0

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self) -> Iterator[dict]:
        ds = self.dataset
        ds.epoch = self.epoch
        ds.roles, ds.skip = resume_plan(ds.worker_batches(), self.consumed)
        kwargs = {"prefetch_factor": self.prefetch_factor, "persistent_workers": False} if self.num_workers else {}
        loader = DataLoader(ds, batch_size=None, num_workers=self.num_workers, **kwargs)
        try:
            yield from self._batches(loader)
        except CorruptShard as e:  # from a worker, the message carries the worker's traceback: keep its last line
            raise CorruptShard(str(e).strip().splitlines()[-1].split("CorruptShard: ", 1)[-1]) from None
        self.epoch += 1
        self.consumed = 0

    def _batches(self, loader: DataLoader) -> Iterator[dict]:
        for batch in loader:
            if batch.get("corrupt"):
                self.corrupt += batch["corrupt"]
            if not batch["sample_id"]:  # only reports samples skipped at the end of a worker's share
                continue
            self.consumed += 1
            yield batch

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "consumed": self.consumed}

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.consumed = int(state["epoch"]), int(state["consumed"])
