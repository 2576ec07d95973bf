"""Image bytes from clients -> arrays, refusing what is not PNG/JPEG, corrupt or too large before
anything big is allocated (the size is read from the header first)."""

from __future__ import annotations

import struct

import cv2
import numpy as np

from service.errors import Invalid, PayloadTooLarge, UnsupportedMedia

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_format(data: bytes, field: str) -> str:
    if data.startswith(PNG_MAGIC):
        return "png"
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    raise UnsupportedMedia(f"{field}: not a PNG or JPEG image")


def header_size(data: bytes, field: str) -> tuple[int, int]:
    """(width, height) from the PNG IHDR or the JPEG start-of-frame marker, without decoding."""
    kind = image_format(data, field)
    if kind == "png":
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise Invalid(f"{field}: corrupt PNG header")
        w, h = struct.unpack(">II", data[16:24])
        return w, h
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            raise Invalid(f"{field}: corrupt JPEG markers")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _JPEG_SOF:
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        i += 2 + length
    raise Invalid(f"{field}: JPEG without a frame header")


def decode(data: bytes, field: str, max_side_px: int, max_pixels: int, color: bool) -> np.ndarray:
    """RGB uint8 (H, W, 3) when ``color``, else the single-channel 8-bit image as stored."""
    if not data:
        raise Invalid(f"{field}: empty file")
    w, h = header_size(data, field)
    if w == 0 or h == 0:
        raise Invalid(f"{field}: image has no pixels")
    if max(w, h) > max_side_px or w * h > max_pixels:
        raise PayloadTooLarge(f"{field}: {w}x{h} px is over the limit ({max_side_px} px a side, {max_pixels} px)")
    flags = cv2.IMREAD_COLOR if color else cv2.IMREAD_UNCHANGED
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise Invalid(f"{field}: corrupt image data")
    if color:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise Invalid(f"{field}: an S-BEV must be a single-channel 8-bit PNG of class ids, got {img.shape} {img.dtype}")
    return img
