"""Headless Chromium for the page tests: render a page and read back its images' sizes."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")

#: A script appended to a copy of a page: records every image's (complete, width, height).
IMAGE_PROBE = ('<script>window.addEventListener("load",function(){var r=[];'
               'document.querySelectorAll("img").forEach(function(i){'
               'r.push([i.complete,i.naturalWidth,i.naturalHeight])});'
               'var p=document.createElement("pre");p.id="imgcheck";'
               'p.textContent=JSON.stringify(r);document.body.appendChild(p);});</script>')


def require_chromium() -> None:
    """Skip (or fail, with DROPLET_REQUIRE_BROWSER=1) when Chromium is not installed."""
    if not CHROMIUM.exists():
        why = "headless Chromium not installed (/usr/bin/chromium; Debian package 'chromium')"
        if os.environ.get("DROPLET_REQUIRE_BROWSER") == "1":
            pytest.fail(why + " but DROPLET_REQUIRE_BROWSER=1")
        pytest.skip(why + ": CI installs it")


def chromium(args, tmp_path: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run headless Chromium with a fresh profile under tmp_path and no background traffic."""
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def image_sizes(html_path: Path, tmp_path: Path) -> list[list]:
    """[complete, naturalWidth, naturalHeight] of every <img> once the page has loaded."""
    probe = html_path.with_name(f"probe-{html_path.name}")
    probe.write_text(html_path.read_text().replace("</body>", IMAGE_PROBE + "</body>"))
    res = chromium(["--virtual-time-budget=5000", "--dump-dom", probe.as_uri()], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    m = re.search(r'<pre id="imgcheck">([^<]*)</pre>', res.stdout)
    assert m, "the probe script did not run"
    return json.loads(m.group(1))
