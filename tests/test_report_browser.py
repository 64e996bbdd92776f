"""The reports rendered in real headless Chromium: every embedded image loads.

Chromium comes from Debian's packages (``.ci/run`` installs it when absent). Without it the tests skip,
except under CI (the ``CI`` environment variable), where they must run.
"""

import os
import re
import shutil
import subprocess
from dataclasses import replace

import pytest

from hexcal.calibration import calibrate
from hexcal.executor import InlineExecutor
from hexcal.report import calibration_page, reproduction_figures, reproduction_page
from hexcal.reproduce import QUICK, reproduce
from hexcal.simulation import example_geometry, paper_sequence, simulate

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

if CHROMIUM is None and not os.environ.get("CI"):
    pytest.skip("chromium is not installed (apt-get install chromium); CI installs it", allow_module_level=True)

# Counts, once the page has loaded, the images the browser decoded (naturalWidth > 0) against all of them.
_CHECK = """<div id="image-check">pending</div><script>
window.addEventListener("load", function () {
  var images = Array.prototype.slice.call(document.images);
  var loaded = images.filter(function (image) { return image.complete && image.naturalWidth > 0; });
  document.getElementById("image-check").textContent = loaded.length + "/" + images.length;
});
</script>"""

_BROKEN_IMAGE = '<img src="data:image/png;base64,iVBORw0KGgoAAAAA" alt="broken">'


def images_loaded(text: str, directory) -> tuple[int, int]:
    """(loaded, total) images of the HTML ``text`` as headless Chromium renders it from a file."""
    assert CHROMIUM is not None, "chromium is required under CI"
    path = directory / "page.html"
    path.write_text(text.replace("</body>", _CHECK + "</body>"), encoding="utf-8")
    profile = directory / "profile"
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={profile}", "--virtual-time-budget=10000", "--dump-dom", path.as_uri()]
    dom = subprocess.run(command, capture_output=True, text=True, timeout=120, check=True).stdout
    match = re.search(r'id="image-check">(\d+)/(\d+)<', dom)
    assert match, f"the check did not run; chromium printed: {dom[:300]!r}"
    return int(match.group(1)), int(match.group(2))


@pytest.fixture(scope="module")
def calibration_html():
    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.001, noise_sensor=0.001, rng=8)
    return calibration_page(calibrate(example_geometry("start"), data, free="base,platform"))


def test_every_image_of_a_calibration_report_loads(calibration_html, tmp_path):
    assert images_loaded(calibration_html, tmp_path) == (4, 4)


def test_the_check_sees_a_broken_image(calibration_html, tmp_path):
    broken = calibration_html.replace("</body>", _BROKEN_IMAGE + "</body>")
    assert images_loaded(broken, tmp_path) == (4, 5)


def test_every_image_of_a_reproduction_report_loads(tmp_path):
    settings = replace(QUICK, methods=("ml",), starts=1, pose_counts=(241,), subsets=1, multistart_iterations=20)
    reproduction = reproduce(settings, InlineExecutor(), progress=False)
    figures = reproduction_figures(reproduction)
    assert images_loaded(reproduction_page(reproduction, figures), tmp_path) == (5, 5)
