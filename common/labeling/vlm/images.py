"""Images for VLM backends: RGB uint8 arrays → PNG bytes / data URLs / PIL, and content hashes.

PNG encoding and decoding is Pillow's; ``decode_png`` reads an 8-bit RGB PNG (what
``encode_png`` writes) back to an array (tests, the stub server).
"""

from __future__ import annotations

import base64
import hashlib
import io

import numpy as np
from PIL import Image, UnidentifiedImageError


def check_rgb(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or min(a.shape[:2]) < 1:
        raise ValueError(f"an image must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
    return np.ascontiguousarray(a)


def image_hash(img: np.ndarray) -> str:
    """Content hash of one image (shape and pixels)."""
    a = np.ascontiguousarray(img)
    h = hashlib.sha256(f"{a.dtype.name}{a.shape}".encode())
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """PNG bytes of an RGB image at zlib ``level`` (0 stored … 9; lossless at every level). On real
    renders level 1 is 2.5× (84 px) to 4× (300 px) faster than level 6 for files 2–8% larger, and 0
    faster again for files about twice as large (measured with ``bench/labeler.py``'s frames)."""
    buf = io.BytesIO()
    to_pil(img).save(buf, format="PNG", compress_level=level)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    """Decode an 8-bit RGB PNG to an (H, W, 3) uint8 array."""
    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as im:
            if im.mode != "RGB":
                raise ValueError(f"only 8-bit RGB PNGs are supported (got mode {im.mode})")
            return np.array(im)
    except UnidentifiedImageError:
        raise ValueError("not a PNG") from None


def data_url(img: np.ndarray, level: int = 1) -> str:
    return "data:image/png;base64," + base64.b64encode(encode_png(img, level)).decode("ascii")


def to_pil(img: np.ndarray) -> Image.Image:
    return Image.fromarray(check_rgb(img))      # (H, W, 3) uint8 → an RGB image
