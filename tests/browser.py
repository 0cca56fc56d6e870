"""Headless Debian Chromium for end-to-end tests (selenium + chromedriver, no downloads)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from selenium import webdriver
from selenium.webdriver.chrome.service import Service


def chromium_paths() -> tuple[str, str]:
    chrome = shutil.which("chromium") or "/usr/bin/chromium"
    driver = shutil.which("chromedriver") or "/usr/bin/chromedriver"
    if not (Path(chrome).exists() and Path(driver).exists()):
        raise RuntimeError("chromium and chromedriver are needed: apt-get install chromium chromium-driver")
    return chrome, driver


def open_browser(width: int = 1280, height: int = 800, extra_flags: list[str] | None = None) -> webdriver.Chrome:
    """Headless Chromium; ``extra_flags`` are added to the command line (e.g. a fake camera:
    ``--use-fake-ui-for-media-stream --use-fake-device-for-media-stream
    --use-file-for-fake-video-capture=<file.y4m>``)."""
    chrome, driver = chromium_paths()
    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    for flag in [
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        # WebGL through SwiftShader: the rerun viewer renders on the CPU.
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--ignore-gpu-blocklist",
        f"--window-size={width},{height}",
        f"--user-data-dir={tempfile.mkdtemp(prefix='exbody-chromium-')}",
        *(extra_flags or []),
    ]:
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=opts)


def count_colour(png_path: Path, rgb: tuple[int, int, int], tol: int = 40) -> int:
    """Pixels of the same hue as `rgb` (shading allowed for) in a screenshot."""
    import numpy as np
    from PIL import Image

    px = np.asarray(Image.open(png_path).convert("RGB"), dtype=np.float64)
    target = np.array(rgb, dtype=np.float64)
    norm = px / np.maximum(px.sum(axis=2, keepdims=True), 1.0)
    close = np.abs(norm - target / target.sum()).max(axis=2) < tol / 255.0
    bright = px.sum(axis=2) > 120
    return int((close & bright).sum())
