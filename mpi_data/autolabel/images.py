"""Images handed to models: the stored init/final frames as they are, or composed side by side."""

from __future__ import annotations

import base64
import io

from PIL import Image

GAP_FRACTION = 0.03  # white gap between the two halves of a side-by-side image, as a share of its width


def image_mime(data: bytes) -> str:
    if data.startswith(b"\x89PNG"):
        return "image/png"
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    raise ValueError("stored image is neither JPEG, PNG nor WebP")


def image_ext(data: bytes) -> str:
    """The shard member extension the writer used for these bytes."""
    return {"image/png": "png", "image/jpeg": "jpg", "image/webp": "webp"}[image_mime(data)]


def decode(data: bytes) -> Image.Image:
    img = Image.open(io.BytesIO(data))
    img.load()
    return img.convert("RGB")


def side_by_side(left: Image.Image, right: Image.Image) -> Image.Image:
    """init on the left, final on the right, same height, a thin white gap between them."""
    if right.height != left.height:
        right = right.resize((max(1, round(right.width * left.height / right.height)), left.height),
                             Image.Resampling.BICUBIC)
    gap = max(2, round(GAP_FRACTION * (left.width + right.width)))
    out = Image.new("RGB", (left.width + gap + right.width, left.height), (255, 255, 255))
    out.paste(left, (0, 0))
    out.paste(right, (left.width + gap, 0))
    return out


def encode_jpeg(img: Image.Image, quality: int = 92) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def data_url(data: bytes) -> str:
    return f"data:{image_mime(data)};base64,{base64.b64encode(data).decode('ascii')}"


def model_images(init: bytes, final: bytes, image_mode: str) -> list[Image.Image]:
    """The PIL images one caption request shows a local model."""
    a, b = decode(init), decode(final)
    return [a, b] if image_mode == "pair" else [side_by_side(a, b)]


def request_images(init: bytes, final: bytes, image_mode: str) -> list[bytes]:
    """The encoded images one caption request sends a server: the stored bytes in pair mode (no re-encoding)."""
    if image_mode == "pair":
        return [init, final]
    return [encode_jpeg(side_by_side(decode(init), decode(final)))]
