"""Image bytes from a request -> ``(H, W, 3)`` uint8 RGB, with messages that say what is wrong.

Accepted: a PNG or JPEG file (any mode PIL converts to RGB; the size is read from the header
before any pixel is decoded, so an oversized file is refused without decompressing it) or raw
RGB rows (``rgb8``: exactly ``width_px * height_px * 3`` bytes, top row first). Inline images
travel as base64 (standard or URL-safe alphabet, optional ``data:...;base64,`` prefix).

>>> import numpy as np
>>> decode_image(bytes(2 * 3 * 3), "rgb8", width_px=3, height_px=2).shape
(2, 3, 3)
"""

from __future__ import annotations

import base64
import binascii
import re

import numpy as np

from protos.dgp.v1 import error_pb2
from services.runtime import codec
from services.runtime.codec import sniff_encoding
from services.runtime.errors import DecodeError

__all__ = ["ImageError", "decode_base64", "sniff_encoding", "decode_image"]

_DATA_URL_RE = re.compile(r"^data:[\w.+/-]*;base64,", re.IGNORECASE)
_WHITESPACE_RE = re.compile(r"\s+")


class ImageError(ValueError):
    """The image bytes cannot be used.

    Attributes:
        malformed: the bytes cannot be parsed at all (bad base64, not a PNG/JPEG); otherwise
            they parse but break a rule (size, pixel count).
    """

    def __init__(self, message: str, *, malformed: bool) -> None:
        super().__init__(message)
        self.malformed = malformed


def decode_base64(text: str, where: str = "image.data") -> bytes:
    """Base64 text -> bytes. Accepts the standard and the URL-safe alphabet, missing ``=``
    padding, embedded whitespace and a ``data:<type>;base64,`` prefix."""
    body = _WHITESPACE_RE.sub("", _DATA_URL_RE.sub("", text.strip(), count=1))
    if not body:
        raise ImageError(f"{where}: empty", malformed=True)
    body += "=" * (-len(body) % 4)
    altchars = b"-_" if ("-" in body or "_" in body) else None
    try:
        return base64.b64decode(body, altchars=altchars, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ImageError(f"{where}: not valid base64 ({exc})", malformed=True) from None


def decode_image(
    data: bytes,
    encoding: str = "auto",
    *,
    width_px: int | None = None,
    height_px: int | None = None,
    max_pixels: int = codec.MAX_IMAGE_PIXELS,
    where: str = "image",
) -> np.ndarray:
    """Decode ``data`` to a C-contiguous ``(H, W, 3)`` uint8 RGB array.

    Args:
        data: the file (PNG/JPEG) or the raw rows (``rgb8``).
        encoding: ``"auto"`` (PNG/JPEG by magic bytes), ``"png"``, ``"jpeg"`` or ``"rgb8"``.
        width_px, height_px: required for ``rgb8``; for files, checked against the file when given.
        max_pixels: largest ``W * H`` accepted [px].
        where: field name used in error messages.

    Raises:
        ImageError: with a message naming the problem (``malformed`` when unparseable).
    """
    if not data:
        raise ImageError(f"{where}: no image bytes", malformed=True)
    if encoding == "rgb8":
        if width_px is None or height_px is None:
            raise ImageError(f"{where}: encoding rgb8 needs width_px and height_px", malformed=False)
        if width_px * height_px > max_pixels:
            raise ImageError(
                f"{where}: {width_px}x{height_px} px exceeds the limit of {max_pixels} pixels",
                malformed=False,
            )
        expected = width_px * height_px * 3
        if len(data) != expected:
            raise ImageError(
                f"{where}: rgb8 data is {len(data)} bytes, but {width_px}x{height_px} px x 3 channels "
                f"= {expected} bytes",
                malformed=False,
            )
        return np.frombuffer(data, dtype=np.uint8).reshape(height_px, width_px, 3).copy()
    sniffed = sniff_encoding(data)
    if encoding == "auto":
        if sniffed is None:
            raise ImageError(
                f"{where}: not a PNG or JPEG file (first bytes {data[:8]!r}); for raw pixels set "
                "encoding rgb8 with width_px and height_px",
                malformed=True,
            )
        encoding = sniffed
    elif encoding not in ("png", "jpeg"):
        raise ImageError(f"{where}: unknown encoding {encoding!r} (png, jpeg, rgb8 or auto)", malformed=True)
    elif sniffed != encoding:
        raise ImageError(
            f"{where}: declared {encoding} but the bytes are {sniffed or 'neither PNG nor JPEG'}",
            malformed=True,
        )
    return _decode_file(data, encoding, width_px, height_px, max_pixels, where)


def _decode_file(
    data: bytes, encoding: str, width_px: int | None, height_px: int | None, max_pixels: int, where: str
) -> np.ndarray:
    try:
        return codec.decode_image_file(
            data, encoding, width_px=width_px, height_px=height_px, max_pixels=max_pixels, where=where
        )
    except DecodeError as exc:
        raise ImageError(str(exc), malformed=exc.code == error_pb2.Error.CODE_MALFORMED) from None
