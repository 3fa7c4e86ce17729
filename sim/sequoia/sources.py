"""Image sources of the virtual Sequoia: ``source(seq_index, when) -> {band: file bytes}``.

A URL names one by its key in :data:`IMAGE_SOURCES` (``sim://sequoia?source=small``): data, never an import
path, so a URL from a configuration file cannot load code. Code hands any callable to ``VirtualSequoia``.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from datetime import datetime

from sim.sequoia.identity import BANDS

ImageSource = Callable[[int, datetime], dict[str, bytes]]
# Told (capture index as given to the image source, {band: file name}) once a capture's files are stored.
FilesListener = Callable[[int, dict[str, str]], None]


def default_image_source(seq_index: int, when: datetime) -> dict[str, bytes]:
    """Small generated images: an RGB JPEG and four 16-bit band TIFFs, different for each capture."""
    import cv2
    import numpy as np
    import tifffile

    rng = np.random.default_rng(seq_index)
    yy, xx = np.mgrid[0:120, 0:160]
    rgb = np.stack(
        [(xx + 7 * seq_index) % 256, (yy * 2) % 256, rng.integers(0, 256, size=(120, 160))], axis=-1
    )
    ok, jpeg = cv2.imencode(".jpg", rgb.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise RuntimeError("cv2 could not encode the RGB JPEG")
    out = {"RGB": jpeg.tobytes()}
    for i, band in enumerate(BANDS[1:]):
        img = ((xx[:48, :64] * 300 + yy[:48, :64] * 200 + 1000 * i + seq_index) % 65536).astype(np.uint16)
        buf = io.BytesIO()
        tifffile.imwrite(buf, img)
        out[band] = buf.getvalue()
    return out


def small_source(seq: int, when: datetime) -> dict[str, bytes]:
    """Camera files of realistic shape but small (RGB 48 kB, bands 24 kB), distinct per capture and band;
    the capture number sits at byte 4, so a reader can tell which capture a file came from."""
    out = {}
    for i, band in enumerate(BANDS):
        size = 48_000 if band == "RGB" else 24_000
        head = b"\xff\xd8\xff\xe0" if band == "RGB" else b"II*\x00"
        pattern = bytes((seq * 31 + i * 7 + k) % 251 for k in range(251))
        out[band] = (head + seq.to_bytes(4, "little") + pattern * (size // 251 + 1))[:size]
    return out


IMAGE_SOURCES: dict[str, ImageSource] = {"generated": default_image_source, "small": small_source}


def image_source(name: str) -> ImageSource:
    """The registered image source ``name``; a name that looks like an import path is refused as such."""
    source = IMAGE_SOURCES.get(name)
    if source is not None:
        return source
    known = ", ".join(sorted(IMAGE_SOURCES))
    if ":" in name or "." in name:
        raise ValueError(f"image source {name!r} names code to import; a URL may only name a registered "
                         f"image source ({known})")
    raise ValueError(f"unknown image source {name!r} (known: {known})")
