"""Open a report in headless Chromium: a screenshot and a check that tables and images render.

Optional: everything here needs a ``chromium`` binary (Debian: ``apt-get install chromium``);
:func:`find_chromium` is the capability check.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
          "--disable-background-networking", "--disable-component-update", "--disable-sync",
          "--hide-scrollbars", "--mute-audio"]

# Appended to a temporary copy of the page only (the report itself has no script).
_CHECK_JS = """<script>
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var broken = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).length;
  var d = document.createElement('pre'); d.id = 'gem3d-check';
  d.textContent = JSON.stringify({images: imgs.length, broken: broken,
    tables: document.querySelectorAll('table').length,
    rows: document.querySelectorAll('table.results tbody tr').length,
    width: document.documentElement.scrollWidth, height: document.documentElement.scrollHeight});
  document.body.appendChild(d);
});
</script>"""


def find_chromium() -> str | None:
    """Path of a Chromium binary, or None (env ``GEM3D_CHROMIUM`` overrides)."""
    env = os.environ.get("GEM3D_CHROMIUM")
    if env and Path(env).exists():
        return env
    for name in ("/usr/bin/chromium", "chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name) if not name.startswith("/") else (name if Path(name).exists() else None)
        if p:
            return p
    return None


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    exe = find_chromium()
    if exe is None:
        raise RuntimeError("chromium not found (install Debian's 'chromium' or set GEM3D_CHROMIUM)")
    with tempfile.TemporaryDirectory(prefix="gem3d-chromium-") as prof:
        return subprocess.run([exe, *_FLAGS, f"--user-data-dir={prof}", *args], capture_output=True,
                              text=True, timeout=timeout)


def screenshot(html_path: str | Path, png_path: str | Path, *, width: int = 1400, height: int = 3000,
               timeout: float = 120.0) -> Path:
    """Screenshot ``html_path`` into ``png_path`` (a ``width`` × ``height`` window)."""
    html_path, png_path = Path(html_path).resolve(), Path(png_path).resolve()
    res = _run([f"--screenshot={png_path}", f"--window-size={width},{height}", "--virtual-time-budget=5000",
                html_path.as_uri()], timeout)
    if not png_path.exists():
        raise RuntimeError(f"chromium wrote no screenshot (exit {res.returncode}): {res.stderr.strip()[-300:]}")
    return png_path


def render_check(html_path: str | Path, *, timeout: float = 120.0) -> dict:
    """Load the page headless and count images (``broken``: not decoded), tables and table rows."""
    src = Path(html_path).read_text()
    with tempfile.TemporaryDirectory(prefix="gem3d-check-") as d:
        probe = Path(d) / "probe.html"
        probe.write_text(src.replace("</body>", _CHECK_JS + "</body>") if "</body>" in src else src + _CHECK_JS)
        res = _run(["--dump-dom", "--virtual-time-budget=5000", probe.as_uri()], timeout)
    m = re.search(r'<pre id="gem3d-check">(.*?)</pre>', res.stdout, re.S)
    if not m:
        raise RuntimeError(f"the page did not finish loading in chromium (exit {res.returncode}): "
                           f"{res.stderr.strip()[-300:]}")
    return json.loads(m.group(1).replace("&quot;", '"'))


def png_stats(png_path: str | Path) -> dict:
    """Size and pixel spread of a PNG: ``std`` near 0 means a blank page."""
    import matplotlib.image as mpimg
    import numpy as np

    a = mpimg.imread(str(png_path))[..., :3]
    rows_with_ink = int((a.std(axis=(1, 2)) > 0.02).sum())
    return {"height": int(a.shape[0]), "width": int(a.shape[1]), "std": float(a.std()),
            "rows_with_ink": rows_with_ink, "non_white": float((a.min(axis=2) < 0.95).mean())}
