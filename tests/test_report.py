"""``jaxtvfc report RUN_DIR``: one self-contained static page per run, checked in a real browser.

The browser checks run headless Chromium (Debian package ``chromium``, installed by ``.ci/run``) on
the page as a file (no server): it loads with no console message at all (a page that throws is
shown to be caught, so the check can fail), the summary table sorts in the page (``#sort=`` on
load), and a screenshot has drawn, non-blank pixels where the page reports its figures to be.
They skip, saying so, where Chromium is not installed.
"""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

from jaxtvfc import cli
from tests.test_sweep_cli import write_sweep

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BIAS = "attack[0].bias"
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian: apt-get "
                                    "install chromium; .ci/run installs it): browser checks of report.html skipped")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """The suite's one sweep (``tests.test_sweep_cli.SPEC``, its kernel shared), two line plots, the page."""
    tmp = tmp_path_factory.mktemp("report")
    out = tmp / "run"
    assert cli.main(["sweep", str(write_sweep(tmp)), "--out", str(out), "--quiet", "--csv"]) == 0
    assert cli.main(["plot", "line", str(out), "--x", "gains.kappa_g", "--metric", "restoration"]) == 0
    assert cli.main(["plot", "line", str(out), "--x", "gains.kappa_g", "--metric", "min_index"]) == 0
    assert cli.main(["report", str(out)]) == 0
    return out


def test_report_is_one_self_contained_page(run_dir):
    page = (run_dir / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>")
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", page)  # nothing fetched from a network
    imgs = re.findall(r'<img[^>]+src="([^"]+)"', page)
    assert len(imgs) == 2 and all(s.startswith("data:image/png;base64,") for s in imgs)
    assert html.escape('key = "gains.kappa_g"', quote=True) in page  # the spec as given
    assert "resolved.toml" in page and "Provenance" in page and "git revision" in page
    assert 'href="table.parquet"' in page and 'href="table.csv"' in page
    # The summary: one row per variant (spec order), its mean over the draws.
    head = re.findall(r"<th[^>]*>(.*?)</th>", re.search(r"<thead><tr>(.*?)</tr></thead>", page).group(1))
    assert head[:3] == ["attack[0].bias", "gains.kappa_g", "gains.kappa_f"]
    rows = re.findall(r"<tr>(<td.*?)</tr>", page)
    cells = [re.findall(r'data-v="([^"]*)"', r) for r in rows]
    table = pd.read_parquet(run_dir / "table.parquet")
    by_variant = table.groupby("variant")
    assert [c[0] for c in cells] == by_variant[BIAS].first().tolist()
    np.testing.assert_array_equal([float(c[1]) for c in cells], by_variant["gains.kappa_g"].first())
    col = head.index("restoration_mean")
    np.testing.assert_allclose([float(c[col]) for c in cells], by_variant["restoration"].mean(), rtol=1e-14)
    assert cli.main(["report", str(run_dir), "--out", str(run_dir / "again.html")]) == 0
    assert (run_dir / "again.html").read_text() == page  # same run, same bytes


def test_report_refuses_a_missing_directory(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path / "nothing")]) == 2
    assert capsys.readouterr().err.startswith("ERROR: ")


def _chromium(args, tmp_path):
    profile = tmp_path / "profile"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--hide-scrollbars",
           "--enable-logging=stderr", "--v=0", f"--user-data-dir={profile}", "--window-size=1200,4000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _console(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ":CONSOLE" in ln or "Uncaught" in ln]


@pytest.mark.slow  # a headless browser
@needs_chromium
def test_browser_catches_a_throwing_page(tmp_path):
    bad = tmp_path / "bad.html"
    bad.write_text("<html><body><script>undefinedFunction();</script></body></html>")
    r = _chromium(["--dump-dom", bad.as_uri()], tmp_path)
    assert any("undefinedFunction" in ln for ln in _console(r.stderr)), r.stderr[-2000:]


@pytest.mark.slow  # a headless browser
@needs_chromium
def test_report_loads_without_console_errors_and_sorts(run_dir, tmp_path):
    r = _chromium(["--dump-dom", (run_dir / "report.html").as_uri() + "#sort=-restoration_mean"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _console(r.stderr) == []
    dom = r.stdout
    assert 'data-ready="1"' in dom
    assert 'data-sorted="-restoration_mean"' in dom
    head = re.search(r"<thead><tr>(.*?)</tr></thead>", dom).group(1)
    col = re.findall(r"<th[^>]*>(.*?)</th>", head).index("restoration_mean")
    body = re.search(r"<tbody>(.*?)</tbody>", dom, re.S).group(1)
    vals = [float(re.findall(r'data-v="([^"]*)"', tr)[col]) for tr in re.findall(r"<tr>(.*?)</tr>", body)]
    assert vals == sorted(vals, reverse=True) and len(vals) == 12


@pytest.mark.slow  # a headless browser
@needs_chromium
def test_report_screenshot_shows_the_figures(run_dir, tmp_path):
    from PIL import Image

    page = (run_dir / "report.html").as_uri()
    dom = _chromium(["--dump-dom", page], tmp_path).stdout
    boxes = json.loads(html.unescape(re.search(r'data-figure-boxes="([^"]*)"', dom).group(1)))
    assert len(boxes) == 2 and all(b[4] for b in boxes)  # both images decoded
    shot = tmp_path / "shot.png"
    r = _chromium([f"--screenshot={shot}", page], tmp_path)
    assert shot.exists(), r.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("L"), dtype=float)
    for x, y, w, h, _ in boxes:
        assert w > 200 and h > 100 and y + h <= img.shape[0], (x, y, w, h, img.shape)
        region = img[y + 5 : y + h - 5, x + 5 : x + w - 5]
        assert region.std() > 10.0 and (region < 128).mean() > 0.005  # drawn: lines, text, not blank
    blank = img[:, -40:]  # the right margin beyond the page's max-width holds nothing
    assert blank.std() < 1.0
