"""The reports rendered in real headless Chromium at 1,400 px: every embedded image loads and is shown
at the full width of the page's column, not upscaled.

Chromium comes from Debian's packages (``.ci/run`` installs it when absent). Without it the tests skip,
except under CI (the ``CI`` environment variable), where they must run.
"""

import json
import os
import re
import shutil
import subprocess
from dataclasses import dataclass, replace

import pytest

from hexcal.calibration import calibrate
from hexcal.examples import example_geometry
from hexcal.executor import InlineExecutor
from hexcal.report import calibration_page
from hexcal.report.reproduction import reproduction_figures, reproduction_page
from hexcal.reproduce import QUICK, reproduce
from hexcal.simulation import paper_sequence, simulate

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

if CHROMIUM is None and not os.environ.get("CI"):
    pytest.skip("chromium is not installed (apt-get install chromium); CI installs it", allow_module_level=True)

# Once the page has loaded: the images the browser decoded (naturalWidth > 0), each image's rendered and
# natural width, and the width of the page's column (a section), as JSON.
_CHECK = """<div id="image-check">pending</div><script>
window.addEventListener("load", function () {
  var images = Array.prototype.slice.call(document.images);
  document.getElementById("image-check").textContent = JSON.stringify({
    loaded: images.filter(function (image) { return image.complete && image.naturalWidth > 0; }).length,
    widths: images.map(function (image) { return image.getBoundingClientRect().width; }),
    natural: images.map(function (image) { return image.naturalWidth; }),
    column: document.querySelector("section").getBoundingClientRect().width});
});
</script>"""

_BROKEN_IMAGE = '<img src="data:image/png;base64,iVBORw0KGgoAAAAA" alt="broken">'

#: The window's width, as a reader's browser on a desktop.
WINDOW = 1400


@dataclass(frozen=True)
class Rendering:
    """What headless Chromium showed of a page: images loaded, each one's rendered and natural width (px),
    and the page column's width (px)."""

    loaded: int
    widths: list[float]
    natural: list[int]
    column: float

    @property
    def total(self) -> int:
        return len(self.widths)


def render(text: str, directory) -> Rendering:
    """The HTML ``text`` as headless Chromium renders it from a file in a window :data:`WINDOW` px wide."""
    assert CHROMIUM is not None, "chromium is required under CI"
    path = directory / "page.html"
    path.write_text(text.replace("</body>", _CHECK + "</body>"), encoding="utf-8")
    profile = directory / "profile"
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={profile}", f"--window-size={WINDOW},5000", "--virtual-time-budget=10000",
               "--dump-dom", path.as_uri()]
    dom = subprocess.run(command, capture_output=True, text=True, timeout=120, check=True).stdout
    match = re.search(r'id="image-check">(\{.*?\})<', dom)
    assert match, f"the check did not run; chromium printed: {dom[:300]!r}"
    return Rendering(**json.loads(match.group(1)))


def assert_full_width(rendering: Rendering) -> None:
    """Every image spans the page's column (which fills a 1,400 px window up to the page's 1,200 px
    measure) at no more than its natural size."""
    assert rendering.column >= 1100, rendering.column
    for width, natural in zip(rendering.widths, rendering.natural, strict=True):
        assert width >= rendering.column - 1, (width, rendering.column)
        assert width <= natural, (width, natural)  # shown at most at its own size: not blurred


@pytest.fixture(scope="module")
def calibration_html():
    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.001, noise_sensor=0.001, rng=8)
    return calibration_page(calibrate(example_geometry("start"), data, free="base,platform"))


def test_every_figure_of_a_calibration_report_loads_at_full_width(calibration_html, tmp_path):
    rendering = render(calibration_html, tmp_path)
    assert (rendering.loaded, rendering.total) == (6, 6)
    assert_full_width(rendering)


def test_the_check_sees_a_broken_image(calibration_html, tmp_path):
    broken = calibration_html.replace("</body>", _BROKEN_IMAGE + "</body>")
    rendering = render(broken, tmp_path)
    assert (rendering.loaded, rendering.total) == (6, 7)


def test_the_check_sees_a_narrow_figure(calibration_html, tmp_path):
    figure = re.search(r"<figure>.*?</figure>", calibration_html, re.DOTALL).group(0)
    narrow = calibration_html.replace("</body>", f'<div style="width: 400px">{figure}</div></body>')
    with pytest.raises(AssertionError, match=r"\(400"):
        assert_full_width(render(narrow, tmp_path))


def test_every_figure_of_a_reproduction_report_loads_at_full_width(tmp_path):
    settings = replace(QUICK, methods=("ml",), starts=1, pose_counts=(241,), subsets=1, multistart_iterations=20)
    reproduction = reproduce(settings, InlineExecutor(), progress=False)
    figures = reproduction_figures(reproduction)
    rendering = render(reproduction_page(reproduction, figures), tmp_path)
    assert (rendering.loaded, rendering.total) == (7, 7)
    assert_full_width(rendering)
