"""The report page in a real browser (issue 12, item 5): headless Chromium loads
index.html and the test fails on an image that does not load or on any console message
or page error. Skipped when no chromium is installed, except under CI=true (.ci/run
installs Debian's chromium when it is missing)."""
import json
import os
import re
import shutil
import subprocess

import pytest

from kfalign import moves
from kfalign import report as R
from kfalign import simulate as S
from kfalign.align import AlignConfig, align
from kfalign.io import write_constants

CHROMIUM = next((shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)
if CHROMIUM is None and os.environ.get("CI", "").lower() != "true":
    pytest.skip("no chromium installed (CI=true makes this a failure; .ci/run installs it)", allow_module_level=True)

# injected into a copy of the page: records page errors (resource errors included, in the
# capture phase), console.error/warn calls, and after the load event which images did not decode
PROBE = """<script>
window.__kf = [];
window.addEventListener('error', function (e) {
  var t = e.target;
  __kf.push('error: ' + (t && t !== window ? (t.tagName + ' ' + (t.getAttribute('src') || t.getAttribute('href'))) : e.message));
}, true);
['error', 'warn'].forEach(function (k) {
  var f = console[k];
  console[k] = function () { __kf.push('console.' + k + ': ' + Array.prototype.join.call(arguments, ' ')); f.apply(console, arguments); };
});
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).map(function (i) { return i.getAttribute('src'); });
  var pre = document.createElement('pre');
  pre.id = 'kf-check';
  pre.textContent = JSON.stringify({images: imgs.length, missing: bad, errors: __kf});
  document.body.appendChild(pre);
});
</script>"""


def browse(index_path, tmp_path):
    """Load the page in headless Chromium: (probe result, console lines of Chromium's log)."""
    assert CHROMIUM, "CI=true but no chromium on the PATH (.ci/run installs Debian's chromium)"
    folder = os.path.dirname(os.path.abspath(index_path))
    probe = os.path.join(folder, "_probe.html")
    text = open(index_path, encoding="utf-8").read()
    assert "<head>" in text
    with open(probe, "w", encoding="utf-8") as f:
        f.write(text.replace("<head>", "<head>" + PROBE, 1))
    try:
        p = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                            f"--user-data-dir={tmp_path / 'chromium-profile'}", "--enable-logging=stderr", "--v=0",
                            "--virtual-time-budget=10000", "--dump-dom", "file://" + probe],
                           capture_output=True, text=True, timeout=120)
    finally:
        os.remove(probe)
    assert p.returncode == 0, p.stderr[-2000:]
    m = re.search(r"<pre id=\"kf-check\">(.*?)</pre>", p.stdout, re.S)
    assert m, f"the probe did not run (no load event?):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}"
    import html

    result = json.loads(html.unescape(m.group(1)))
    console = [line for line in p.stderr.splitlines() if ":CONSOLE" in line]
    return result, console


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    d = tmp_path_factory.mktemp("browser")
    geo = S.telescope(n_planes=6)
    truth = moves.random_misalignment(geo, {"Tx": 0.03, "Ty": 0.03}, seed=1, exclude=("mod00", "mod05"))
    hits, _ = S.simulate_tracks(moves.apply_deltas(geo, truth), 800, seed=2)
    res = align(geo, hits, dofs=["Tx", "Ty"], config=AlignConfig(fix=["mod00", "mod05"]))
    res.write(d / "c.json")
    write_constants(d / "truth.json", {n: {"delta": list(v)} for n, v in truth.items()})
    index = R.make_report(geo, hits, [d / "c.json", d / "c.json"], d / "truth.json", out_dir=d / "rep",
                          labels=["first", "second"], max_tracks=500)
    return index


def test_report_page_loads_every_image_without_console_errors(page, tmp_path):
    n_img = len(re.findall(r"<img ", open(page, encoding="utf-8").read()))
    assert n_img >= 8
    result, console = browse(page, tmp_path)
    assert result["images"] == n_img
    assert result["missing"] == [], result
    assert result["errors"] == [], result
    assert console == [], console


def test_the_browser_check_sees_a_missing_image(page, tmp_path):
    # the same page with one PNG gone: the check must fail
    rep = tmp_path / "rep"
    shutil.copytree(os.path.dirname(page), rep)
    (rep / "pulls.png").unlink()
    result, _ = browse(rep / "index.html", tmp_path)
    assert result["missing"] == ["pulls.png"]
    assert any("pulls.png" in e for e in result["errors"])


def test_the_browser_check_sees_a_console_error(page, tmp_path):
    rep = tmp_path / "rep"
    shutil.copytree(os.path.dirname(page), rep)
    text = (rep / "index.html").read_text(encoding="utf-8")
    (rep / "index.html").write_text(text.replace("</body>", "<script>console.error('bad');</script></body>"),
                                    encoding="utf-8")
    result, console = browse(rep / "index.html", tmp_path)
    assert result["errors"] == ["console.error: bad"] and console
