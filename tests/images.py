"""Image files for the bad-input tests."""

from __future__ import annotations

import io
import struct
import zlib

from PIL import Image


def png_declaring(width: int, height: int, mode: str = "RGB") -> bytes:
    """A 2x2 PNG (Pillow ``mode``) whose header is rewritten to declare ``width`` x ``height`` (its CRC fixed)."""
    buffer = io.BytesIO()
    Image.new(mode, (2, 2)).save(buffer, format="PNG")
    data = bytearray(buffer.getvalue())
    struct.pack_into(">II", data, 16, width, height)
    struct.pack_into(">I", data, 29, zlib.crc32(bytes(data[12:29])))
    return bytes(data)
