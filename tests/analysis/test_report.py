"""analysis.report: every section, figures embedded, nothing from the network, summary.json;
and the page rendered by headless Chromium with every figure loaded."""

import base64
import dataclasses
import html
import json
import re
import shutil
import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from analysis.evaluation import evaluate
from analysis.report import validation_parts
from analysis.models import ModelSet
from analysis.report import (FIGURE_CAPTIONS, NO_BOUND_CAPTIONS, SECTIONS, ReportData, _fill,
                             render_html, summary, write_report)
from tests.browser import image_sizes, require_chromium, screenshot
from tests.synthetic_runs import validation_runs

MODELS = ModelSet.published()
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"


def _bound(models, R, theta, phi, power):
    return np.full(R.shape, 0.4), np.full(R.shape, np.deg2rad(1.5)), np.full(R.shape, 0.04)


def _calibration_figure(title: str) -> Figure:
    fig = Figure(figsize=(4, 3))
    ax = fig.add_subplot()
    x = np.linspace(-3, 3, 50)
    ax.plot(x, np.cos(x))
    ax.set_title(title)
    return fig


@pytest.fixture(scope="module")
def data() -> ReportData:
    ev = evaluate(validation_runs(MODELS, seed=11, scale=0.5, repeats=5), MODELS, bound=_bound)
    fits = {"sensor S(alpha)": pd.DataFrame({"parameter": ["c0", "c4", "k"],
                                             "value": [1.0, 0.98, 0.126],
                                             "stderr": [0.01, 0.02, 0.003]})}
    return ReportData(
        source="synthetic test data", seed=11, quick=True,
        world={"noise": {"model": "gaussian", "sigma": 2.0}, "note": "<script>x</script>"},
        rig={"measure": {"attempts": 5}},
        sweeps=ev.sweeps.assign(rig_estimate_s=ev.sweeps["rig_time_s"] * 1.1),
        calibration_figures={k: _calibration_figure(k) for k in ("4a", "4b", "4c")},
        fits=fits, fit_stats={"sensor S(alpha)": {"reduced chi2": 1.02, "points": 400}},
        fit_text="sensor: c0 = 1.000 +- 0.010\n", noise=MODELS.noise.to_dict(),
        wall_time_s=12.5, generated="2024-01-01 00:00 UTC",
        **validation_parts(ev, platform=MODELS.platform))


def _images(page: str) -> list[tuple[str, bytes]]:
    out = []
    for mime, b64 in re.findall(r'<img src="data:(image/[a-z+]+);base64,([A-Za-z0-9+/=]+)"', page):
        out.append((mime, base64.b64decode(b64, validate=True)))
    return out


def _png_size(blob: bytes) -> tuple[int, int]:
    assert blob[:8] == b"\x89PNG\r\n\x1a\n" and blob[12:16] == b"IHDR"
    return struct.unpack(">II", blob[16:24])


def test_every_section_and_figure(data):
    page = render_html(data)
    for anchor, heading in SECTIONS:
        assert f'<section id="{anchor}">' in page
        assert html.escape(heading) in page
    for key in ("4a", "4b", "4c", "5", "6", "7"):
        assert f'id="fig-{key}"' in page
    imgs = _images(page)
    assert len(imgs) == 6 == page.count("<img ")
    for mime, blob in imgs:
        assert mime == "image/png"
        w, h = _png_size(blob)
        assert w > 100 and h > 100
    assert "Quick run" in page
    for c in data.claims:
        assert c.statement in page
    # the claims table names each estimator's column in its header
    thead = re.search(r'<table class="claims"><thead>(.*?)</thead>', page).group(1)
    for est in data.claims_by_estimator:
        assert f"<th>{html.escape(est)}</th>" in thead
    assert "c4" in page and "0.02" in page            # fit table with uncertainties
    assert "dry-run estimate" in page


def test_nothing_from_the_network_and_no_script(data):
    page = render_html(data)
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", page, re.I)
    assert "http://" not in page and "https://" not in page
    assert "<script" not in page.lower()              # the world's text is escaped
    assert "&lt;script&gt;" in page
    assert not re.search(r"@import|url\(", page)


def test_summary_json_has_the_numbers(data, tmp_path):
    html_path, json_path = write_report(data, tmp_path / "report" / "index.html",
                                        summary_path=tmp_path / "summary.json")
    assert html_path.stat().st_mode & 0o777 == 0o644 == json_path.stat().st_mode & 0o777
    assert html_path.read_text().startswith("<!DOCTYPE html>")
    s = json.loads(json_path.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert [c["id"] for c in s["claims"]] == ["C1", "C2", "C3", "C4", "C5"]
    for c, mine in zip(s["claims"], data.claims):
        assert c["holds"] == bool(mine.holds)
        if mine.decided:
            assert c["value"] == pytest.approx(mine.value)
    optional = {"ml", "firmware-2013-calibrated"}
    assert set(s["claims_by_estimator"]) == {"paper", "firmware-2013"} | (
        optional & set(s["claims_by_estimator"]))
    assert s["quick"] is True
    assert {r["run"] for r in s["sweeps"]} == {"range", "bearing", "heading"}
    assert set(s["figures"]) == {"5", "6", "7"}
    assert s["comparison"] and "bound_rms" in s["comparison"][0]
    assert s["fits"]["sensor S(alpha)"][1]["stderr"] == pytest.approx(0.02)
    default = write_report(data, tmp_path / "b" / "index.html")[1]
    assert default == tmp_path / "b" / "summary.json" and default.is_file()


def _section(page: str, anchor: str) -> str:
    return re.search(rf'<section id="{anchor}">(.*?)</section>', page, re.S).group(1)


def test_noise_section_shows_the_noise_figures_with_captions(data):
    qq = _calibration_figure("qq")
    qq.set_label("QQ plot of the standardised residuals, power 255.")
    d = dataclasses.replace(data, noise_figures={"noise-qq-255": qq,
                                                 "noise-intensity": _calibration_figure("i")},
                            captions={"noise-intensity": "Reported entry vs intensity <sd band>."})
    page = render_html(d)
    noise = _section(page, "noise")
    assert noise.count("<img ") == 2 and page.count("<img ") == 8
    assert noise.index('id="fig-noise-intensity"') < noise.index('id="fig-noise-qq-255"')
    assert "<figcaption>QQ plot of the standardised residuals, power 255.</figcaption>" in noise
    assert "<figcaption>Reported entry vs intensity &lt;sd band&gt;.</figcaption>" in noise
    assert "Per-entry noise sd" in noise                   # the model's table stays
    assert summary(d) == summary(data)                     # figures are not numbers
    alone = render_html(dataclasses.replace(d, noise={}))
    noise = _section(alone, "noise")
    assert "No noise model." in noise and noise.count("<img ") == 2
    assert "<img " not in _section(render_html(data), "noise")


def test_captions_say_when_figures_5_to_7_have_no_band():
    runs = validation_runs(MODELS, seed=3, scale=0.3, repeats=3)
    with_band = ReportData(**validation_parts(evaluate(runs, MODELS, bound=_bound),
                                              platform=MODELS.platform))
    without = ReportData(**validation_parts(evaluate(runs, MODELS, bound=False),
                                            platform=MODELS.platform))
    for key in ("5", "6", "7"):
        assert html.escape(FIGURE_CAPTIONS[key]) in render_html(with_band)
        assert html.escape(NO_BOUND_CAPTIONS[key]) in render_html(without)
        assert "Cramer-Rao sd." not in _section(render_html(without), "validation")


def test_durations_in_the_shared_format():
    sweeps = pd.DataFrame([{"run": "range", "positions": 5, "measurements": 50, "failed": 0,
                            "spurious": 0, "attempts": 50, "rig_time_s": 7503.0,
                            "wall_time_s": 12.34}])
    page = render_html(ReportData(sweeps=sweeps, wall_time_s=184.0))
    assert '<td class="num">2 h 05 min 03 s</td>' in page
    assert '<td class="num">12.3 s</td>' in page
    assert "rig time 2 h 05 min 03 s; wall time 3 min 04 s." in page


def test_the_template_escapes_and_refuses_wrong_slots():
    assert _fill("empty", text="<b>&") == '<p class="empty">&lt;b&gt;&amp;</p>'
    assert _fill("section", anchor="a", heading="h", body=_fill("empty", text="x")) == \
        '<section id="a"><h2>h</h2><p class="empty">x</p></section>'
    with pytest.raises(ValueError, match="body"):
        _fill("section", anchor="a", heading="h")
    with pytest.raises(ValueError, match="colour"):
        _fill("empty", text="x", colour="red")


def test_chromium_renders_every_figure(data, tmp_path):
    require_chromium()
    html_path, _ = write_report(data, tmp_path / "report" / "index.html")
    shot = tmp_path / "report.png"
    assert screenshot(html_path, shot, tmp_path, 1200, 4000) == (1200, 4000)
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(shot, ARTIFACTS / "report.png")
    sizes = image_sizes(html_path, tmp_path)
    assert len(sizes) == 6
    for complete, nw, nh in sizes:
        assert complete and nw > 100 and nh > 100


def test_captions_explain_a_constant_firmware_offset_and_ml_below_the_bound():
    import pandas as pd
    from analysis.report import caption_notes
    R = np.arange(6.0, 30.0, 2.0)
    fw = pd.DataFrame({"estimator": "firmware-2013", "range_cm": R, "mean": 4.0 + 0.1 * np.sin(R),
                       "count": 50})
    ml = pd.DataFrame({"estimator": "ml", "range_cm": R, "mean": 0.0, "count": 50,
                       "rms": np.where(R < 12, 0.9, 1.1), "bound_sd": 1.0})
    notes = caption_notes("5", pd.concat([fw, ml], ignore_index=True))
    assert any("near-constant +4.0 cm" in n for n in notes)
    assert any("below the Cramer-Rao sd at 3 of 12 positions" in n and "10 %" in n for n in notes)
    spread = fw.assign(mean=np.linspace(-3, 6, R.size))
    assert caption_notes("5", spread) == []
