"""A cheap structural check of JPEG bytes: markers and frame size, without decoding pixels.

The writer copies camera images byte for byte and must not pay for a decode (about 8 ms per
1600x900 image). Walking the marker segments up to the frame header and looking for the end
marker catches what actually happens to files on disk (truncation, a wrong or empty file, an
image of the wrong size); ``verify`` still decodes every image fully.
"""

from __future__ import annotations

import struct

__all__ = ["jpeg_size"]

# Start-of-frame markers that carry the image size (baseline, progressive, lossless, arithmetic).
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, *range(0xD0, 0xD8)}


def jpeg_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` in pixels from the frame header of JPEG bytes.

    Raises:
        ValueError: no start-of-image marker, a broken marker segment, no frame header, or no
            end-of-image marker at the end (a truncated file).
    """
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no start-of-image marker)")
    # Writers may pad after the end marker; zeros are the only padding seen in practice.
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise ValueError("JPEG has no end-of-image marker (truncated)")
    pos = 2
    n = len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            raise ValueError(f"JPEG marker expected at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in _STANDALONE:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        if length < 2 or pos + 2 + length > n:
            raise ValueError(f"JPEG segment at byte {pos} runs past the end")
        if marker in _SOF:
            if length < 7:
                raise ValueError("JPEG frame header too short")
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            if width == 0 or height == 0:
                raise ValueError(f"JPEG frame header says {width}x{height}")
            return int(width), int(height)
        if marker == 0xDA:  # start of scan before any frame header
            break
        pos += 2 + length
    raise ValueError("JPEG has no frame header")
