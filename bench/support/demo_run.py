"""A finished seed-0 `vinemap demo` run, for the benches that judge or re-process one when none is given."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def run_demo(out: Path, seed: int = 0) -> Path:
    """Run the demo into ``out`` (its progress on stderr, so a bench's stdout stays one JSON line)."""
    cmd = [sys.executable, "-m", "vinemap", "demo", "--seed", str(seed), "--serve", "0", "--out", str(out)]
    subprocess.run(cmd, check=True, stdout=sys.stderr)
    return out
