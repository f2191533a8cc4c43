"""Images for VLM backends: RGB uint8 arrays → PNG bytes / data URLs / PIL, and content hashes.

The PNG encoder is the standard library's zlib (no Pillow needed for the ``openai`` backend);
``decode_png`` reads back what ``encode_png`` writes (tests, the stub server).
"""

from __future__ import annotations

import base64
import hashlib
import struct
import zlib

import numpy as np

_SIG = b"\x89PNG\r\n\x1a\n"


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


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png(img: np.ndarray, level: int = 6) -> bytes:
    a = check_rgb(img)
    h, w, _ = a.shape
    rows = np.zeros((h, 1 + 3 * w), np.uint8)      # filter byte 0 (None) before every row
    rows[:, 1:] = a.reshape(h, 3 * w)
    return (_SIG + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(rows.tobytes(), level)) + _chunk(b"IEND", b""))


def decode_png(data: bytes) -> np.ndarray:
    """Decode an 8-bit RGB PNG with filter type 0 on every row (what ``encode_png`` writes)."""
    if not data.startswith(_SIG):
        raise ValueError("not a PNG")
    pos, idat = len(_SIG), b""
    w = h = 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        tag, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if tag == b"IHDR":
            w, h, depth, color = struct.unpack(">IIBB", body[:10])
            if (depth, color) != (8, 2):
                raise ValueError("only 8-bit RGB PNGs are supported")
        elif tag == b"IDAT":
            idat += body
        elif tag == b"IEND":
            break
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    if rows[:, 0].any():
        raise ValueError("PNG row filters other than 0 are not supported")
    return rows[:, 1:].reshape(h, w, 3).copy()


def data_url(img: np.ndarray) -> str:
    return "data:image/png;base64," + base64.b64encode(encode_png(img)).decode("ascii")


def to_pil(img: np.ndarray):
    from PIL import Image

    return Image.fromarray(check_rgb(img))      # (H, W, 3) uint8 → an RGB image
