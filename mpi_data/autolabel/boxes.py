"""Open-vocabulary boxes for frames whose object_of_change box is missing or mostly cropped away.

The detector is any local zero-shot object-detection folder (OWL-ViT, OWLv2, Grounding DINO, ...) loaded with
`AutoModelForZeroShotObjectDetection` and its processor, prompted with the record's noun. The best-scoring box is
kept with its score (the threshold is applied when labels are written, so a changed threshold reuses the cached
detections). Boxes are in pixels of the stored image, clamped to it. Human boxes are never removed: an auto box is
added beside them with `source="auto:<detector>"` and its `score`.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from mpi_data.autolabel.captions import Failure
from mpi_data.autolabel.images import decode
from mpi_data.autolabel.local import batched, resolve_device, torch_dtype
from mpi_data.records import Box, TripletRecord

log = logging.getLogger(__name__)
MIN_SIDE_PX = 1.0


@dataclass(frozen=True)
class BoxRequest:
    sample_id: str
    slot: str
    query: str
    image: bytes


@dataclass(frozen=True)
class BoxAnswer:
    box: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1 in stored-image pixels
    score: float | None = None
    error: Failure | None = None
    detail: str = ""


def box_slots_to_fill(rec: TripletRecord, slots: Iterable[str], min_visible: float) -> list[str]:
    """Slots with no object_of_change box keeping at least `min_visible` of itself inside the image."""
    frames = rec.frames()
    return [s for s in slots if not any(b.visible >= min_visible for b in frames[s].target_boxes())]


def with_auto_box(rec: TripletRecord, slot: str, box: tuple[float, float, float, float], score: float, tag: str,
                  noun: str | None) -> TripletRecord:
    frame = rec.frames()[slot]
    x0, y0, x1, y1 = box
    new = Box(object_type="object_of_change", noun=rec.text.noun, noun_readable=noun, x0=x0, y0=y0, x1=x1, y1=y1,
              visible=1.0, source=tag, score=min(1.0, max(0.0, score)))
    return rec.model_copy(update={slot: frame.model_copy(update={"boxes": [*frame.boxes, new]})})


def clamp_box(box, width: int, height: int) -> tuple[float, float, float, float] | None:
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = float(width), float(height)
    x0, x1 = sorted((min(max(x0, 0.0), w), min(max(x1, 0.0), w)))
    y0, y1 = sorted((min(max(y0, 0.0), h), min(max(y1, 0.0), h)))
    x0, y0, x1, y1 = (round(v, 2) for v in (x0, y0, x1, y1))
    if x1 - x0 < MIN_SIDE_PX or y1 - y0 < MIN_SIDE_PX:
        return None
    return x0, y0, x1, y1


class BoxDetector:
    """Best box per (image, query) from a local zero-shot detector, batched."""

    def __init__(self, folder: str, *, device: str = "auto", dtype: str = "auto", batch_size: int = 8):
        import torch
        from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

        try:
            self.processor = AutoProcessor.from_pretrained(folder)
            self.model = AutoModelForZeroShotObjectDetection.from_pretrained(folder, dtype=torch_dtype(dtype))
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"cannot load {folder!r} as a zero-shot object detector: {e}; pass a local OWL-ViT, "
                             "OWLv2 or Grounding DINO folder") from e
        self.device = resolve_device(device)
        self.model.to(self.device).eval()
        self.torch = torch
        self.batch_size = batch_size
        # OWLv2 pads images to a square (bottom/right) and predicts boxes relative to that square
        self.square = self.model.config.model_type == "owlv2"
        post = self.processor.post_process_grounded_object_detection
        self._post_args = set(inspect.signature(post).parameters)

    def stream(self, requests: Iterable[BoxRequest]) -> Iterator[tuple[BoxRequest, BoxAnswer]]:
        for batch in batched(requests, self.batch_size):
            yield from zip(batch, self._answer(batch), strict=True)

    def close(self) -> None:
        self.model = None

    def _answer(self, batch: list[BoxRequest]) -> list[BoxAnswer]:
        try:
            return self._detect(batch)
        except Exception as e:  # noqa: BLE001 - a detector failure is a per-sample finding
            if len(batch) == 1:
                log.warning("detection on %s %s failed: %r", batch[0].sample_id, batch[0].slot, e)
                return [BoxAnswer(error=Failure.model_error, detail=f"{type(e).__name__}: {e}"[:300])]
            return [a for r in batch for a in self._answer([r])]

    def _detect(self, batch: list[BoxRequest]) -> list[BoxAnswer]:
        torch = self.torch
        images = [decode(r.image) for r in batch]
        labels = [[r.query] for r in batch]
        inputs = self.processor(text=labels, images=images, return_tensors="pt")
        dtype = self.model.dtype
        inputs = {k: (v.to(self.device, dtype=dtype) if v.is_floating_point() else v.to(self.device))
                  for k, v in inputs.items() if hasattr(v, "to")}
        with torch.inference_mode():
            outputs = self.model(**inputs)
        sizes = [(max(im.size),) * 2 if self.square else (im.height, im.width) for im in images]
        kwargs = {"threshold": 0.0, "target_sizes": sizes}
        if "input_ids" in self._post_args:
            kwargs["input_ids"] = inputs.get("input_ids")
        if "text_labels" in self._post_args:
            kwargs["text_labels"] = labels
        if "text_threshold" in self._post_args:
            kwargs["text_threshold"] = 0.0
        results = self.processor.post_process_grounded_object_detection(outputs, **kwargs)
        answers = []
        for im, res in zip(images, results, strict=True):
            scores = res["scores"].float().cpu()
            if scores.numel() == 0:
                answers.append(BoxAnswer(error=Failure.no_detection, detail="the detector returned no box"))
                continue
            order = torch.argsort(scores, descending=True, stable=True).tolist()
            boxes = res["boxes"].float().cpu()
            for i in order:  # the best box that keeps an area inside the image
                box = clamp_box(boxes[i].tolist(), im.width, im.height)
                if box is not None:
                    answers.append(BoxAnswer(box=box, score=round(float(scores[i]), 4)))
                    break
            else:
                answers.append(BoxAnswer(error=Failure.no_detection, detail="no box with area inside the image"))
        return answers
