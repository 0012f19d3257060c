"""The viewer at /ui and the API docs at /docs in a real headless browser (Debian's chromium driven by
selenium through chromium-driver), against a real ``rice serve`` on loopback, with the browser unable to
reach anything but loopback: everything the pages load must come from the service.

Without chromium and chromedriver (``make browser-deps``) the browser tests skip; the checks that need
no browser run anyway. ``RICE_UI_SCREENSHOT=docs/viewer.png`` also saves the viewer's screenshot after
refining the demo frame there (``make viewer-screenshot``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import httpx
import pytest

from service.config import Settings
from service.server import ThreadedServer

REPO = Path(__file__).resolve().parents[1]
UI_DIR = REPO / "service" / "ui"
DEMO = REPO / "rice_engine" / "assets" / "demo"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
WINDOW = (1366, 768)  # a small laptop screen

needs_browser = pytest.mark.skipif(
    not (CHROMIUM and CHROMEDRIVER),
    reason="chromium and chromedriver not installed (Debian: `make browser-deps`, i.e. apt-get install chromium "
           "chromium-driver)")


# --------------------------------------------------------------------------- no browser needed
def test_ui_files_load_nothing_from_outside() -> None:
    """No absolute URL, protocol-relative URL or @import in the viewer's files: all of it is served here."""
    for p in sorted(UI_DIR.iterdir()):
        text = p.read_text()
        for m in re.finditer(r"""(?:src|href)\s*=\s*["']([^"']*)|url\(([^)]*)\)|@import|fetch\(\s*[`"']([^`"']*)""",
                             text):
            url = next((g for g in m.groups() if g is not None), m.group(0))
            assert not re.match(r"^\s*(?:[a-z][a-z0-9+.-]*:|//|@import)", url, re.I) or url.startswith("data:"), \
                f"{p.name}: {m.group(0)!r}"


@pytest.fixture(scope="module")
def keyed_server():
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="service.testing:StubRefiner", queue_size=4, api_key="ui-test-key", log_level="warning")
    srv = ThreadedServer(s).start(wait_ready_s=30)
    yield srv
    srv.stop()


def test_pages_and_assets_are_public_the_api_is_not(keyed_server) -> None:
    url = keyed_server.http_url
    for path, ctype in (("/ui", "text/html"), ("/ui/assets/app.js", "javascript"), ("/ui/assets/png.js", "javascript"),
                        ("/ui/assets/style.css", "text/css"), ("/ui/demo/rgb.png", "image/png"),
                        ("/ui/demo/meta.json", "application/json"), ("/docs", "text/html"),
                        ("/docs/assets/swagger-ui-bundle.js", "javascript"), ("/docs/assets/swagger-ui.css", "text/css")):
        r = httpx.get(url + path)
        assert r.status_code == 200 and ctype in r.headers["content-type"], (path, r.status_code)
    assert (DEMO / "depth.png").read_bytes() == httpx.get(url + "/ui/demo/depth.png").content
    assert "http" not in httpx.get(url + "/docs").text  # no CDN
    assert httpx.get(url + "/ui/demo/labels.png").status_code == 404  # ground truth is not part of the demo
    assert httpx.get(url + "/ui/demo/..%2Fmeta.json").status_code == 404
    assert httpx.get(url + "/v1/models").status_code == 401
    assert httpx.get(url + "/v1/models", headers={"X-API-Key": "ui-test-key"}).status_code == 200
    assert httpx.get(url + "/ui/", follow_redirects=True).url.path == "/ui"


# --------------------------------------------------------------------------- in the browser
@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={WINDOW[0]},{WINDOW[1]}", "--hide-scrollbars", "--force-device-scale-factor=1",
                # nothing but loopback: a proxy that does not exist for everything else, and no DNS
                "--proxy-server=http://127.0.0.1:9", "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
                "--no-first-run", "--disable-extensions", "--disable-background-networking", "--disable-sync",
                "--disable-component-update", "--disable-default-apps", "--lang=en-US"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(executable_path=CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    # --window-size is the window's; make the page's viewport WINDOW
    dw, dh = driver.execute_script("return [outerWidth - innerWidth, outerHeight - innerHeight]")
    driver.set_window_size(WINDOW[0] + dw, WINDOW[1] + dh)
    yield driver
    driver.quit()


def wait(driver, cond, timeout: float = 60):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout, poll_frequency=0.1).until(lambda d: cond(d))


def loaded_from(driver) -> list[str]:
    return driver.execute_script("return [location.href].concat(performance.getEntriesByType('resource')"
                                 ".map(e => e.name))")


def assert_all_local(driver, origin: str) -> None:
    outside = [u for u in loaded_from(driver) if not (u.startswith(origin + "/") or u.startswith("data:")
                                                      or u.startswith("blob:"))]
    assert not outside, f"loaded from outside the service: {outside}"


def severe_logs(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def open_viewer_with_demo(driver, url: str) -> None:
    from selenium.webdriver.common.by import By

    driver.get(url + "/ui")
    wait(driver, lambda d: d.find_element(By.ID, "server").text.startswith("model "))
    driver.find_element(By.ID, "demo").click()
    wait(driver, lambda d: len(d.find_elements(By.CSS_SELECTOR, ".drop.has")) == 4)


CANVAS_STATS = """
const c = document.getElementById(arguments[0]);
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
const colours = new Set();
for (let i = 0; i < d.length; i += 4 * 37) colours.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
return [c.width, c.height, colours.size];
"""


@needs_browser
def test_viewer_refines_the_demo_frame(browser, real_service, tmp_path) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    url = real_service.url
    browser.get_log("browser")  # drop what earlier pages logged
    open_viewer_with_demo(browser, url)
    meta = json.loads((DEMO / "meta.json").read_text())
    assert float(browser.find_element(By.NAME, "fx").get_attribute("value")) == meta["intrinsics"]["fx"]
    browser.find_element(By.ID, "refine").click()
    wait(browser, lambda d: d.find_element(By.ID, "result").get_attribute("data-state") == "done"
         or d.find_element(By.ID, "error").is_displayed(), timeout=300)
    assert not browser.find_element(By.ID, "error").is_displayed(), browser.find_element(By.ID, "error").text

    # the table and the stats are the server's answer to the same request made by any client
    files = {k: (f"{k}.png", (DEMO / f"{k}.png").read_bytes(), "image/png") for k in ("rgb", "depth", "initial")}
    params = {"intrinsics": meta["intrinsics"], "depth_scale": meta["depth_scale"], "outputs": ["labels", "uncertainty"]}
    files["params"] = (None, json.dumps(params), "application/json")
    same = httpx.post(url + "/v1/refine", files=files, timeout=300).json()
    rows = browser.find_elements(By.CSS_SELECTOR, "#objects tbody tr")
    assert len(rows) == same["num_objects"] > 0
    table = [[td.text for td in r.find_elements(By.TAG_NAME, "td")] for r in rows]
    assert table == [[str(o["id"]), str(o["area"]), f"{o['confidence']:.2f}", o["op"]] for o in same["objects"]]
    stats = browser.find_element(By.ID, "stats").text
    assert f"graphs\n{same['stats']['graphs']}" in stats and "queue wait" in stats
    caption = browser.find_element(By.ID, "cap-refined").text
    assert caption.startswith(f"{same['num_objects']} objects · score {same['score']:.3f}")

    # three overlays drawn at the frame's size, none blank
    for cv in ("cv-initial", "cv-refined", "cv-uncertainty"):
        w, h, colours = browser.execute_script(CANVAS_STATS, cv)
        assert (w, h) == (same["width"], same["height"]) and colours > 50, (cv, w, h, colours)

    # usable on a laptop screen: nothing wider than the window, the three views side by side
    assert browser.execute_script("return document.documentElement.scrollWidth <= window.innerWidth")
    tops = {browser.find_element(By.ID, cv).rect["y"] for cv in ("cv-initial", "cv-refined", "cv-uncertainty")}
    assert len(tops) == 1
    if path := os.environ.get("RICE_UI_SCREENSHOT"):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(path)
    browser.save_screenshot(str(tmp_path / "viewer.png"))

    # keyboard: 2 shows the refined view alone, 0 all three; arrows walk the table; Esc clears the selection
    body = browser.find_element(By.TAG_NAME, "body")
    body.send_keys("2")
    assert browser.find_element(By.ID, "views").get_attribute("data-focus") == "2"
    assert not browser.find_element(By.ID, "cv-initial").is_displayed()
    body.send_keys("0")
    assert browser.find_element(By.ID, "cv-initial").is_displayed()
    rows[0].click()
    rows[0].send_keys(Keys.ARROW_DOWN)
    if len(rows) > 1:
        assert "sel" in rows[1].get_attribute("class")
    # the mouse over the refined view names the object under it
    cv = browser.find_element(By.ID, "cv-refined")
    from selenium.webdriver import ActionChains

    o = same["objects"][0]
    x0, y0, x1, y1 = o["bbox"]
    scale = cv.rect["width"] / same["width"]
    ActionChains(browser).move_to_element_with_offset(
        cv, ((x0 + x1) / 2 - same["width"] / 2) * scale, ((y0 + y1) / 2 - same["height"] / 2) * scale).perform()
    assert re.search(r"object \d+|background", browser.find_element(By.ID, "hover").text)

    assert_all_local(browser, url)
    assert not severe_logs(browser)


@needs_browser
def test_viewer_shows_the_servers_problem_for_a_bad_file(browser, real_service, tmp_path) -> None:
    from selenium.webdriver.common.by import By

    url = real_service.url
    open_viewer_with_demo(browser, url)
    bad = tmp_path / "depth.txt"
    bad.write_text("this is not a depth image\n")
    browser.find_element(By.CSS_SELECTOR, "input[name=depth]").send_keys(str(bad))
    wait(browser, lambda d: "depth.txt" in d.find_element(By.CSS_SELECTOR, ".drop[data-part=depth] .file").text)
    browser.find_element(By.ID, "refine").click()
    error = wait(browser, lambda d: d.find_element(By.ID, "error").is_displayed() and d.find_element(By.ID, "error"))

    # the message is the server's own problem+json for the same upload
    meta = json.loads((DEMO / "meta.json").read_text())
    files = {k: (f"{k}.png", (DEMO / f"{k}.png").read_bytes(), "image/png") for k in ("rgb", "initial")}
    files["depth"] = ("depth.txt", bad.read_bytes(), "text/plain")
    files["params"] = (None, json.dumps({"intrinsics": meta["intrinsics"], "depth_scale": meta["depth_scale"]}))
    problem = httpx.post(url + "/v1/refine", files=files, timeout=60).json()
    assert problem["status"] == 400 and problem["field"] == "depth"
    assert error.text == f"400 {problem['title']}: {problem['detail']}"
    assert error.get_attribute("data-field") == "depth"
    assert browser.find_element(By.CSS_SELECTOR, ".drop[data-part=depth]").get_attribute("aria-invalid") == "true"
    assert browser.find_element(By.ID, "result").get_attribute("data-state") != "busy"
    assert_all_local(browser, url)


@needs_browser
def test_docs_render_offline(browser, real_service) -> None:
    from selenium.webdriver.common.by import By

    url = real_service.url
    browser.get_log("browser")  # drop what earlier pages logged
    browser.get(url + "/docs")
    wait(browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, ".swagger-ui .opblock")) >= 5)
    paths = {e.text.replace("\u200b", "") for e in browser.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")}
    assert {"/v1/refine", "/v1/score", "/v1/models", "/healthz", "/readyz"} <= paths, paths
    assert "RICE refinement service" in browser.find_element(By.CSS_SELECTOR, ".swagger-ui .info .title").text
    assert_all_local(browser, url)
    assert not severe_logs(browser)
