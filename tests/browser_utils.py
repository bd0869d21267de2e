"""Helpers for the real-browser tests: headless Debian Chromium driven by playwright-python (no `playwright install`).

Launch recipe from docs/viser_notes.md: a persistent context in a fresh user-data dir, new headless mode, software
WebGL (SwiftShader), an 800x600 viewport.
"""

from __future__ import annotations

import io
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader",
]
QUERY_INPUT = "xpath=//label[normalize-space(text())='{label}']/ancestor::div[.//input][1]//input[not(@type='hidden')]"


def chromium_available() -> bool:
    if not Path(CHROMIUM).exists() or shutil.which(CHROMIUM) is None:
        return False
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return False
    return True


def launch(playwright: object, user_dir: Path) -> object:
    """A persistent Chromium context (the caller closes it)."""
    return playwright.chromium.launch_persistent_context(  # type: ignore[attr-defined]
        str(user_dir), executable_path=CHROMIUM, headless=True, ignore_default_args=["--headless"], args=ARGS,
        viewport={"width": 800, "height": 600},
    )


def node_names(page: object, prefix: str = "/") -> list[str]:
    """Scene node names the page's viser client currently holds (``window.__viserMutable.nodeRefFromName``)."""
    return page.evaluate(  # type: ignore[attr-defined]
        """(p) => { const m = window.__viserMutable; if (!m || !m.nodeRefFromName) return [];
                    return Object.keys(m.nodeRefFromName).filter(k => k.startsWith(p) && m.nodeRefFromName[k]); }""",
        prefix,
    )


def node_position(page: object, name: str) -> list[float] | None:
    """World-frame-free local position of a node's three.js object, or None."""
    return page.evaluate(  # type: ignore[attr-defined]
        """(n) => { const m = window.__viserMutable; const r = m && m.nodeRefFromName[n];
                    const o = r && (r.current !== undefined ? r.current : r);
                    return o && o.position ? [o.position.x, o.position.y, o.position.z] : null; }""",
        name,
    )


def wait_until(fn: Callable[[], object], timeout: float, what: str, interval: float = 0.2) -> object:
    end = time.monotonic() + timeout
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def canvas_variance(page: object) -> float:
    """Pixel variance of a screenshot of the page's 3D canvas (0 = blank)."""
    from PIL import Image

    png = page.locator("canvas").first.screenshot()  # type: ignore[attr-defined]
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64)
    return float(img.var())


def fast_mapper_config():  # type: ignore[no-untyped-def]
    """A MapperConfig light enough for a browser test to map a small room in seconds (keyframe every 4 frames,
    2 + 1 iterations)."""
    from opengs_fusion.mapping.mapper import MapperConfig

    return MapperConfig(keyframe_every=4, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=2,
                        iters_window=1, downsample=4)
