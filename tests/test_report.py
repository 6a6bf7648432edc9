"""``jaxtvfc report RUN_DIR``: one self-contained static page per run, a research summary (headline,
figures, summary table, provenance, configuration last), checked in a real browser.

The browser checks run headless Chromium (Debian package ``chromium``, installed by ``.ci/run``) on
the page as a file (no server): it loads with no console message at all (a page that throws is
shown to be caught, so the check can fail), the summary table sorts in the page (``#sort=`` on
load; list values element-wise), no table is wider than its container, every image decodes, and
a screenshot has drawn, non-blank pixels where the page reports its figures to be.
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


def _sections(page: str) -> list[str]:
    return re.findall(r'<h2 id="([^"]+)"', page)


def test_report_is_one_self_contained_page(run_dir):
    page = (run_dir / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>")
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", page)  # nothing fetched from a network
    imgs = re.findall(r'<img[^>]+src="([^"]+)"', page)
    assert len(imgs) == 2 and all(s.startswith("data:image/png;base64,") for s in imgs)
    # Results first, configuration last: headline, figures, summary, provenance, configuration.
    assert page.index('class="headline"') < page.index('id="figures"')
    assert _sections(page) == ["figures", "summary", "provenance", "config", "data"]
    head = page[page.index('class="headline"'):page.index('id="figures"')]
    table = pd.read_parquet(run_dir / "table.parquet")
    assert f"{len(table):,} runs (12 variants x 2 draws" in head and "s wall" in head
    assert "Command: <code>jaxtvfc sweep " in head
    from jaxtvfc.views.table import aggregate

    a = aggregate(table, by=[], metrics=["restoration"])
    assert (f"restoration R_s [s]</b>: {a['restoration_mean'][0]:.4g} [{a['restoration_ci_low'][0]:.4g}, "
            f"{a['restoration_ci_high'][0]:.4g}]") in head  # the key number with its interval over draws
    assert html.escape('key = "gains.kappa_g"', quote=True) in page  # the spec as given (in Configuration)
    assert "resolved.toml" in page and "git revision" in page and "chunk size" in page and "devices" in page
    assert 'href="table.parquet"' in page and 'href="table.csv"' in page
    # The summary: one row per variant grouped by the swept keys, units in the head, mean [interval].
    heads = re.findall(r'<th[^>]*data-name="([^"]*)"', re.search(r'<table class="sortable" id="summary-table">(.*?)</thead>',
                                                                 page).group(1))
    assert heads[:3] == ["attack[0].bias", "gains.kappa_g", "gains.kappa_f"]
    assert "attack[0].<wbr>bias [m]</th>" in page and "restoration R_<wbr>s [s] mean [95 % t]" not in page
    body = re.search(r'<table class="sortable" id="summary-table">.*?<tbody>(.*?)</tbody>', page, re.S).group(1)
    cells = [re.findall(r'data-v="([^"]*)"', r) for r in re.findall(r"<tr>(.*?)</tr>", body)]
    by_variant = table.groupby("variant")
    assert [json.loads(c[0]) for c in cells] == [json.loads(b) for b in by_variant[BIAS].first()]
    np.testing.assert_allclose([float(c[1]) for c in cells], by_variant["gains.kappa_g"].first())
    col = heads.index("restoration")
    np.testing.assert_allclose([float(c[col]) for c in cells], by_variant["restoration"].mean(), rtol=1e-14)
    assert cli.main(["report", str(run_dir), "--out", str(run_dir / "again.html")]) == 0
    assert (run_dir / "again.html").read_text() == page  # same run, same bytes


def test_report_of_a_fresh_sweep_draws_default_figures(run_dir, tmp_path):
    """No figures in the directory: the page draws a heatmap per main metric in memory (nothing
    written into the run directory), captioned with the figure's title."""
    import shutil as sh

    from jaxtvfc.views.report import build_html

    fresh = tmp_path / "fresh"
    sh.copytree(run_dir, fresh, ignore=sh.ignore_patterns("figures", "*.html"))
    before = sorted(p.name for p in fresh.rglob("*"))
    page = build_html(fresh)
    assert sorted(p.name for p in fresh.rglob("*")) == before
    caps = re.findall(r"<figcaption>(.*?)</figcaption>", page)
    assert caps and caps[0] == "spec: restoration (mean over 2 draw(s))"  # gains.kappa_f: a panel per value
    assert "Default figures, drawn for this page" in page


def test_report_of_a_run_and_of_a_results_folder(tmp_path, capsys):
    """A ``jaxtvfc run`` directory: its metrics (the numbers of metrics.json) and its overview; a
    results folder with REPORT.md: rendered as HTML, figures in natural order, captions from the
    PNGs' titles; a folder of loose PNGs and a missing folder are refused."""
    import matplotlib.pyplot as plt

    from jaxtvfc.views import figure, style
    from jaxtvfc.views.report import build_html
    from tests.test_sweep_cli import BASE

    (tmp_path / "s.toml").write_text(BASE)
    out = tmp_path / "run"
    assert cli.main(["run", str(tmp_path / "s.toml"), "--out", str(out), "--quiet"]) == 0
    page = build_html(out)
    m = json.loads((out / "metrics.json").read_text())
    assert _sections(page)[:2] == ["metrics", "figures"]
    assert f"<b>restoration R_s [s]</b>: {m['restoration']:.4g}</li>" in page
    assert f'<td class="s">min_index</td><td class="n">{m["min_index"]:.4g}</td>' in page
    assert "overview.png" in page and "peak memory" in page and "jaxtvfc run " in page
    res = tmp_path / "res"
    res.mkdir()
    for name, title in (("fig10_kl", "Fig. 10: KL"), ("fig3_index", "Fig. 3: index"), ("fig9", "Fig. 9")):
        fig, ax = plt.subplots(figsize=(3.0, 2.0))
        ax.plot([0, 1])
        ax.set_title(title)
        figure.save_figure(fig, res / name)
        plt.close(fig)
    assert style.png_title(res / "fig3_index.png") == "Fig. 3: index"
    capsys.readouterr()
    assert cli.main(["report", str(res)]) == 2  # loose PNGs: not a run directory
    assert capsys.readouterr().err.startswith(f"ERROR: {res}: not a run directory")
    (res / "REPORT.md").write_text("# Claims\n\n| claim | value | verdict |\n|---|---|---|\n| one | \\|x\\| = 1 | supported |\n"
                                   "| two | 2 | partly |\n| three | 3 | supported |\n\n![the KL](fig10_kl.png)\n")
    page = build_html(res)
    assert "<h1>Claims</h1>" in page and "<td>one</td>" in page and "<details><summary>REPORT.md" not in page
    assert "Key numbers: 3 claims: 2 supported, 1 partly" in page  # the verdict column counted (\| is text)
    assert re.findall(r"<figcaption>([^<(]*)", page) == ["Fig. 3: index ", "Fig. 9 ", "Fig. 10: KL "]
    assert re.findall(r'style="width:([0-9.]+)in"', page) == ["3.00"] * 3  # sized from the PNG's inches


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


def _sorted_column(dom: str, name: str) -> list[str]:
    table = re.search(r'<table class="sortable" id="summary-table"[^>]*>(.*?)</table>', dom, re.S).group(1)
    heads = re.findall(r'<th[^>]*data-name="([^"]*)"', table)
    col = heads.index(name)
    body = re.search(r"<tbody>(.*?)</tbody>", table, re.S).group(1)
    return [re.findall(r'data-v="([^"]*)"', tr)[col] for tr in re.findall(r"<tr>(.*?)</tr>", body)]


@pytest.mark.slow  # a headless browser
@needs_chromium
def test_report_loads_without_console_errors_and_sorts(run_dir, tmp_path):
    r = _chromium(["--dump-dom", (run_dir / "report.html").as_uri() + "#sort=-restoration"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _console(r.stderr) == []
    dom = r.stdout
    assert 'data-ready="1"' in dom
    assert 'data-sorted="-restoration"' in dom
    vals = [float(v) for v in _sorted_column(dom, "restoration")]
    assert vals == sorted(vals, reverse=True) and len(vals) == 12
    # List values sort element-wise as numbers: [2, 2] above [0.5, 0.5] descending (as text "[2" < "[0").
    dom = _chromium(["--dump-dom", (run_dir / "report.html").as_uri() + f"#sort=-{BIAS}"], tmp_path).stdout
    vecs = [json.loads(v) for v in _sorted_column(dom, BIAS)]
    assert vecs == sorted(vecs, reverse=True) and vecs[0] == [2.0, 2.0]


@pytest.mark.slow  # a headless browser
@needs_chromium
def test_report_screenshot_shows_the_figures(run_dir, tmp_path):
    from PIL import Image

    page = (run_dir / "report.html").as_uri()
    dom = _chromium(["--dump-dom", page], tmp_path).stdout
    boxes = json.loads(html.unescape(re.search(r'data-figure-boxes="([^"]*)"', dom).group(1)))
    assert len(boxes) == 2 and all(b[4] for b in boxes)  # both images decoded
    over = json.loads(html.unescape(re.search(r'data-table-overflow="([^"]*)"', dom).group(1)))
    assert over and all(o[1] == 0 and o[2] == 0 for o in over), over  # no table wider than its container
    shot = tmp_path / "shot.png"
    r = _chromium([f"--screenshot={shot}", page], tmp_path)
    assert shot.exists(), r.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("L"), dtype=float)
    for x, y, w, h, _ in boxes:
        assert w > 150 and h > 100 and y + h <= img.shape[0], (x, y, w, h, img.shape)
        region = img[y + 5 : y + h - 5, x + 5 : x + w - 5]
        assert region.std() > 10.0 and (region < 128).mean() > 0.005  # drawn: lines, text, not blank
    blank = img[:, -40:]  # the right margin beyond the page's max-width holds nothing
    assert blank.std() < 1.0
