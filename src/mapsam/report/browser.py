"""A headless Chromium that loads a page offline and saves what it drew (the report's checks).

The flags keep it off the network (no background requests, no component updates) and draw
WebGL on the CPU (SwiftShader), so it runs on a machine without a screen or a GPU.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

from mapsam.errors import InputError

FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader", "--disable-background-networking", "--no-first-run",
    "--disable-component-update", "--disable-sync", "--disable-quic",
)  # fmt: skip


def chromium() -> str | None:
    """The Chromium on the PATH (Debian's ``chromium``), or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(page: Path, out: Path, size: tuple[int, int], budget_ms: int = 5000) -> None:
    """Load ``page`` and write a ``size`` (width, height) PNG of it once its scripts ran
    (virtual time ``budget_ms``)."""
    exe = chromium()
    if exe is None:
        raise InputError("no Chromium on the PATH (Debian: apt-get install chromium)")
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            [exe, *FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
             f"--virtual-time-budget={budget_ms}", f"--screenshot={Path(out).resolve()}",
             Path(page).resolve().as_uri()],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
