"""The camera's own angle values: ``Camera:Pitch`` / ``Camera:Roll`` in an image's XMP (the Sequoia's IMU),
and the true up they give in the camera's frame (the levelling and the twist correction read them)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

_XMP_ANGLE = {
    k: (
        re.compile(rf'Camera:{k}="([-+0-9.eE]+)"'.encode()),
        re.compile(rf"<Camera:{k}>([-+0-9.eE]+)</Camera:{k}>".encode()),
    )
    for k in ("Pitch", "Roll")
}


def camera_angles(path: Path) -> tuple[float, float] | None:
    """(pitch, roll) degrees from an image's XMP ``Camera:`` tags, or None: pitch of the optical axis above
    the horizon, roll about it (0 when the image x axis is level)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(256 * 1024)
    except OSError:
        return None
    out = []
    for key in ("Pitch", "Roll"):
        m = _XMP_ANGLE[key][0].search(head) or _XMP_ANGLE[key][1].search(head)
        if m is None:
            return None
        out.append(float(m.group(1)))
    return out[0], out[1]


def up_in_camera(path: Path) -> np.ndarray | None:
    """The true up in the OpenCV camera frame of the image at ``path``, from its angle values, or None."""
    ang = camera_angles(path)
    if ang is None:
        return None
    sp, sr = math.sin(math.radians(ang[0])), math.sin(math.radians(ang[1]))
    return np.array([-sr, -math.sqrt(max(0.0, 1.0 - sp * sp - sr * sr)), sp])
