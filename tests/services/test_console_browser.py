"""GET /console in a real headless Chromium (selenium + Debian's chromium/chromium-driver) against
a real stack: `serve --preset debug` as OS processes on free loopback ports, with a token, while
`robot_client simulate --future` drives the simulated robot through it.

The page loads, shows the robot's three views, the imagined frames and a plot after the first
request, and updates on the next one without a reload; an accessibility pass (axe-core's WCAG
rules: alt text, labels, contrast) and a narrow (375 px) layout follow. Screenshots are written to
$GEACT_TEST_ARTIFACTS (default $TMPDIR/geact-test-artifacts/); GEACT_UPDATE_DOCS=1 also copies the wide one
to docs/console.png. Skips, saying why, where chromium, chromedriver or selenium are missing
(`make sysdeps` installs the first two with apt, the `test` extra the last)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import httpx
import pytest

from services.launcher import free_port
from tests.fixtures.network import endpoint, kill_group, popen, wait_for

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "browser-test-token"
ROBOT = "sim"  # robot_client's robot id
REPLACED_FRAME = re.compile(r"/console/frames/\S+ - Failed to load resource: .*status of 404")
CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
CHROMEDRIVER = shutil.which("chromedriver")
try:
    import selenium  # noqa: F401
    SELENIUM = True
except ImportError:
    SELENIUM = False

pytestmark = [
    pytest.mark.timeout(1800),
    pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                       reason="no headless Chromium/chromedriver: apt-get install chromium chromium-driver "
                              "(`make sysdeps` does)"),
    pytest.mark.skipif(not SELENIUM, reason="selenium is not installed (pip install -e '.[test]')"),
]


def artifacts() -> Path:
    # a temporary folder unless asked for one: tests write nothing into the repository
    out = Path(os.environ.get("GEACT_TEST_ARTIFACTS", Path(tempfile.gettempdir()) / "geact-test-artifacts"))
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    http_port, ep = free_port(), endpoint(free_port())
    url = f"http://127.0.0.1:{http_port}"
    log = tmp_path_factory.mktemp("console") / "serve.log"
    env = dict(os.environ, GEACT_API_TOKEN=TOKEN)
    with open(log, "w") as out:
        launcher = popen(
            [sys.executable, "-m", "services.cli", "serve", "--preset", "debug", "--http-port", str(http_port),
             "--zenoh-listen", ep, "--stage-timeout", "60", "--ready-timeout", "1200"],
            cwd=ROOT, env=env, start_new_session=True, stdout=out, stderr=subprocess.STDOUT)
    try:
        # ~30 s on 2 idle cores; far longer when a training job holds them (four processes import torch)
        wait_for(lambda: httpx.get(f"{url}/readyz", timeout=1).status_code == 200, 1200, "the stack to be ready", 0.5)
        yield {"url": url, "launcher": launcher, "log": log, "env": env}
    finally:
        kill_group(launcher)


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1280,900", "--force-device-scale-factor=1", "--no-first-run"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_script_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def js(driver, script: str, *args):
    return driver.execute_script(script, *args)


ROBOT_STATE = """
const s = document.querySelector(`article.robot[data-robot="${arguments[0]}"]`);
if (!s) return null;
const imgs = [...s.querySelectorAll('img.current')];
const fut = [...s.querySelectorAll('.future img')];
const ok = (i) => i.complete && i.naturalWidth > 0;
return {seq: Number(s.dataset.seq), views: imgs.length, views_loaded: imgs.filter(ok).length,
        view_width: imgs.map(i => i.naturalWidth), future: fut.length, future_loaded: fut.filter(ok).length,
        srcs: imgs.map(i => i.getAttribute('src')),
        joints: s.querySelectorAll('svg.joint').length,
        lines: [...s.querySelectorAll('svg.joint polyline.exec')]
            .filter(p => p.getAttribute('points').split(' ').length >= 2).length,
        exec_n: s.querySelector('.plot-caption').textContent,
        timing: [...s.querySelectorAll('.timing tbody tr')].map(r => r.dataset.stage),
        total_ms: s.querySelector('.timing tr.total td.num').textContent};
"""


CONTRAST = """
const rgb = (s) => s.match(/[0-9.]+/g).slice(0, 3).map(Number);
const lum = (c) => { const [r, g, b] = c.map(v => {
                       v /= 255; return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4; });
                     return 0.2126 * r + 0.7152 * g + 0.0722 * b; };
const ratio = (a, b) => { const [x, y] = [lum(rgb(a)), lum(rgb(b))].sort((p, q) => q - p);
                          return (x + 0.05) / (y + 0.05); };
const css = (el, prop) => getComputedStyle(el)[prop];
const svg = document.querySelector('svg.joint');
const bg = css(svg, 'backgroundColor');
const track = css(document.querySelector('.track'), 'backgroundColor');
const seg = (cls) => css(document.querySelector(cls), 'backgroundColor');
return {svg_text: [...document.querySelectorAll('svg.joint text')].map(t => ratio(css(t, 'fill'), bg)),
        graphics: {executed: ratio(css(svg.querySelector('.exec'), 'stroke'),
                                   css(svg.querySelector('.exec-bg'), 'fill')),
                   planned: ratio(css(svg.querySelector('.plan'), 'stroke'), bg),
                   compute: ratio(seg('.seg-compute'), track), queue: ratio(seg('.seg-queue'), track),
                   hop: ratio(seg('.seg-hop'), track)}};
"""


QUIET = ("return document.body.dataset.state === 'live' && document.readyState === 'complete' "
         "&& [...document.images].every(i => i.complete)")


def _robot(driver) -> dict | None:
    return js(driver, ROBOT_STATE, ROBOT)


def _loaded(st: dict | None, seq_above: int = 0) -> bool:
    return bool(st and st["seq"] > seq_above and st["views"] == 3 and st["views_loaded"] == 3
                and st["future"] == 18 and st["future_loaded"] == 18 and st["lines"] == 14
                and all(f"/{st['seq']}/" in s for s in st["srcs"]))


def _screenshot(driver, path: Path, width: int, mobile: bool = False) -> None:
    """The whole page: the viewport is made as tall as the document, then put back."""
    metrics = {"width": width, "deviceScaleFactor": 1, "mobile": mobile}
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", dict(metrics, height=800))
    height = js(driver, "return document.documentElement.scrollHeight")
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", dict(metrics, height=min(height, 5000)))
    # The new size is laid out and painted by the second animation frame (no fixed sleep).
    driver.execute_async_script("requestAnimationFrame(() => requestAnimationFrame(arguments[0]))")
    try:
        driver.save_screenshot(str(path))
    finally:
        driver.execute_cdp_cmd("Emulation.clearDeviceMetricsOverride", {})


def test_console_follows_a_running_simulation(stack, browser):
    url = stack["url"]
    browser.get(f"{url}/console")  # no cookie yet: a page that says how to get in
    assert "not authorized" in browser.title and "/console?token=" in js(browser, "return document.body.textContent")

    browser.get(f"{url}/console?token={TOKEN}")  # -> cookie, redirected to /console
    assert browser.current_url == f"{url}/console"
    wait_for(lambda: js(browser, "return document.body.dataset.state") == "live", 30, "the event stream")
    assert js(browser, "return document.getElementById('empty').hidden") is False
    workers = js(browser, "return [...document.querySelectorAll('#workers-body tr')].map(r => "
                          "[r.cells[0].textContent, Number(r.cells[1].textContent)])")
    assert [w[0] for w in workers] == ["grounding", "encode", "plan", "idm", "decode"]
    assert all(n >= 1 for _, n in workers), workers
    js(browser, "window.__sameDocument = true;")  # survives only if the page never reloads

    # Paced at 30 Hz as a robot is (--async), and for as long as the test needs it (the finally stops
    # it): a robot that stops after a fixed number of calls can be done before the page has loaded
    # one request's frames, and then no "next request" ever comes (it failed so on a fresh clone
    # unpaced, and could paced on a loaded machine).
    sim = popen(
        [sys.executable, "-m", "robot_client", "simulate", "--task", "pick-red-cube-left", "--policy", "remote",
         "--server", url, "--future", "--timeout", "60", "--async", "--episodes", "1000"],
        cwd=ROOT, env=stack["env"], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: _loaded(_robot(browser)), 180, "the first request's views, futures and plot", 0.25)
        first = _robot(browser)
        assert first["view_width"] == [384, 384, 384]
        assert "the first 30 are executed" in first["exec_n"]
        assert first["timing"] == ["parse", "grounding", "encode", "plan", "idm", "total"]  # decode follows the chunk
        assert float(first["total_ms"]) > 0
        assert js(browser, "return document.getElementById('empty').hidden") is True

        wait_for(lambda: _loaded(_robot(browser), first["seq"]), 180, "the next request", 0.25)
        second = _robot(browser)
        assert second["srcs"] != first["srcs"]
        assert js(browser, "return window.__sameDocument === true"), "the page reloaded"
        p50 = js(browser, "return document.querySelector('.timing tr.total').cells[3].textContent")
        assert p50 not in ("", "–")
        _screenshot(browser, artifacts() / "console.png", 1280)
    finally:
        kill_group(sim)
    if os.environ.get("GEACT_UPDATE_DOCS") == "1":
        shutil.copyfile(artifacts() / "console.png", ROOT / "docs" / "console.png")
    # SEVERE entries are script errors and failed loads; the one 401 is the first, refused page. A
    # 404 on a frame is a request replaced twice before the page fetched it (the store keeps the
    # latest and the one before, services/gateway/console/store.py): the page shows the newer one,
    # whose frames _loaded saw load. A page that lags on a loaded machine meets it; nothing else may fail.
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE" and "401" not in e["message"]
              and not REPLACED_FRAME.search(e["message"])]
    assert not errors, errors


def test_console_accessibility(stack, browser):
    """axe-core (WCAG 2 A/AA rules, including image alt text, labels and colour contrast) finds
    nothing, and every image and chart carries a text alternative."""
    browser.set_window_size(1280, 900)
    browser.get(f"{stack['url']}/console")
    wait_for(lambda: _loaded(_robot(browser)), 60, "the robot panel")
    missing = js(browser, """
        return [...document.querySelectorAll('img')].filter(i => !(i.getAttribute('alt') || '').trim()).length
             + [...document.querySelectorAll('[role=img]')]
                 .filter(e => !(e.getAttribute('aria-label') || '').trim()).length
             + [...document.querySelectorAll('table')].filter(t => !t.querySelector('caption')).length;""")
    assert missing == 0
    assert js(browser, "return document.documentElement.lang") == "en"
    # axe cannot see behind SVG text (it reports it "incomplete"): measure it here, and the
    # graphics' non-text contrast (WCAG 1.4.11, 3:1) against what they are drawn on.
    c = js(browser, CONTRAST)
    assert c["svg_text"] and min(c["svg_text"]) >= 4.5, c
    assert min(c["graphics"].values()) >= 3.0, c
    try:
        from axe_selenium_python import Axe
    except ImportError:
        pytest.skip("axe-selenium-python is not installed (pip install -e '.[test]'); the text checks passed")
    axe = Axe(browser)
    axe.inject()
    results = axe.run(options="{runOnly: {type: 'tag', values: ['wcag2a', 'wcag2aa']}}")
    ran = {r["id"] for r in results["passes"] + results["violations"] + results["incomplete"]}
    assert {"image-alt", "color-contrast", "html-has-lang", "document-title"} <= ran, sorted(ran)
    assert not results["violations"], axe.report(results["violations"])


def test_console_narrow_window(stack, browser):
    """375 CSS px (a phone): one column of views, the joints in two columns (one per arm), and
    nothing wider than the window."""
    browser.get(f"{stack['url']}/console")
    browser.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                            {"width": 375, "height": 800, "deviceScaleFactor": 1, "mobile": True})
    try:
        wait_for(lambda: _loaded(_robot(browser)), 60, "the robot panel")
        layout = js(browser, """
            const cols = (sel) => getComputedStyle(document.querySelector(sel)).gridTemplateColumns.split(' ').length;
            const w = document.documentElement.clientWidth;
            const over = [...document.querySelectorAll('main *')].filter(e => e.getBoundingClientRect().right > w + 1)
                .map(e => e.tagName + '.' + e.className).slice(0, 5);
            return {width: w, scroll: document.documentElement.scrollWidth, views: cols('.views'),
                    joints: cols('.joints'), over: over};""")
        assert layout["width"] == 375 and layout["scroll"] <= 375, layout
        assert layout["views"] == 1 and layout["joints"] == 2 and not layout["over"], layout
        _screenshot(browser, artifacts() / "console-narrow.png", 375, mobile=True)
    finally:
        browser.execute_cdp_cmd("Emulation.clearDeviceMetricsOverride", {})


def test_sigterm_with_a_console_open(stack, browser):
    """An open event stream does not hold the gateway's shutdown: on the launcher's SIGTERM the
    gateway ends the stream at once instead of waiting for the browser to hang up."""
    browser.get(f"{stack['url']}/console?token={TOKEN}")  # the cookie, should this test run alone
    # Live, and no frame still loading: the event stream is then the page's only open response.
    # SIGTERM while frames loaded raced them (uvicorn rightly waits on a frame being served, and says so).
    wait_for(lambda: js(browser, QUIET), 60, "the event stream, and every frame loaded")
    launcher = stack["launcher"]
    launcher.send_signal(signal.SIGTERM)
    # The gateway has a 5 s grace before the launcher kills it: 60 s only catches a launcher that hangs.
    assert launcher.wait(60) == 0
    log = stack["log"].read_text()
    # The stream ended with the signal: uvicorn never waited on it (it says so when it does).
    assert "Waiting for connections to close" not in log, log[-2000:]
    assert "timeout graceful shutdown exceeded" not in log, log[-2000:]
    assert "did not stop" not in log, log[-2000:]  # the launcher's SIGKILL after the grace
    # And the page saw its stream end (EventSource's error), not a connection cut by a kill only.
    wait_for(lambda: js(browser, "return document.body.dataset.state") != "live", 30, "the page to see the stream end")
