"""The /ui page in a real headless Chromium (selenium): a real `svgf serve`, a tiny sequence, every control.

Screenshots of each step go to ``tmp_path/ui-*/`` and, when ``SVGF_ARTEFACTS`` is set, are copied there.
Skips, saying why, where selenium, Chromium or chromedriver is missing (``apt-get install chromium
chromium-driver``; ``pip install selenium``). This file is also the fake server of the error test
(``python tests/test_ui_browser.py``: `server.serve.run` on a numpy engine that can hold a frame).
"""

from __future__ import annotations

import io
import os
import re
import shutil
import signal
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # (run as a script: the fake server)
    sys.path.insert(0, str(ROOT))

from tests.test_server_support import FakeDenoiser, FakeEngine, _spawn, free_port, have_opencl_pipeline  # noqa: E402

W, H, N = 64, 48, 4
TOKEN = "ui-secret"


def _browser_missing() -> str | None:
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium not installed (pip install selenium)"
    if not _chromium():
        return "Chromium not found (apt-get install chromium chromium-driver)"
    if not shutil.which("chromedriver"):
        return "chromedriver not found (apt-get install chromium-driver)"
    return None


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


pytestmark = pytest.mark.skipif(_browser_missing() is not None, reason=str(_browser_missing()))


@pytest.fixture
def browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    downloads = tmp_path / "downloads"
    downloads.mkdir()
    opts = webdriver.ChromeOptions()
    opts.binary_location = _chromium()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,1000",
              "--force-device-scale-factor=1"):
        opts.add_argument(a)
    opts.add_experimental_option("prefs", {"download.default_directory": str(downloads),
                                           "download.prompt_for_download": False})
    drv = webdriver.Chrome(options=opts, service=Service(shutil.which("chromedriver")))
    drv.set_page_load_timeout(20)
    drv.downloads = downloads
    try:
        yield drv
    finally:
        drv.quit()


class Shots:
    """Numbered screenshots in `folder` (copied to SVGF_ARTEFACTS/<folder name> when set)."""

    def __init__(self, drv, folder: Path):
        self.drv, self.folder, self.n = drv, folder, 0
        folder.mkdir(parents=True, exist_ok=True)

    def __call__(self, name: str) -> Path:
        self.n += 1
        p = self.folder / f"{self.n:02d}_{name}.png"
        self.drv.save_screenshot(str(p))
        out = os.environ.get("SVGF_ARTEFACTS")
        if out:
            dst = Path(out) / self.folder.name
            dst.mkdir(parents=True, exist_ok=True)
            shutil.copy(p, dst / p.name)
        return p


def wait(cond, timeout: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def write_sequence(folder: Path, n: int = N, refs: bool = True) -> tuple[list[Path], list[Path]]:
    from datasets_gen.synthetic import scene
    from denoiser.io import write_canonical, write_image

    noisy, ref = [], []
    for t in range(1, n + 1):
        fr, clean = scene(W, H, t, speed=1.0)
        noisy.append(folder / "noisy" / f"frame_{t:04d}.exr")
        write_canonical(noisy[-1], fr)
        if refs:
            ref.append(folder / "ref" / f"frame_{t:04d}.exr")
            write_image(ref[-1], clean, half=False)
    return noisy, ref


def text(drv, id_: str) -> str:
    return drv.find_element("id", id_).text


def login(drv, url: str, token: str) -> None:
    drv.get(url + "/ui")
    box = drv.find_element("id", "token")
    box.clear()
    box.send_keys(token)
    drv.find_element("id", "connect").click()


def error_text(drv) -> str:
    return drv.execute_script("const e = document.getElementById('error'); return e.hidden ? '' : "
                              "document.getElementById('error-text').textContent;")


def run_sequence(drv, noisy: list[Path], refs: list[Path] | None) -> None:
    """Pick the files (a new pick replaces the last: chromedriver adds to a multiple input) and press Start."""
    drv.execute_script("for (const id of ['files', 'refs']) document.getElementById(id).value = '';")
    drv.find_element("id", "files").send_keys("\n".join(str(p) for p in noisy))
    if refs:
        drv.find_element("id", "refs").send_keys("\n".join(str(p) for p in refs))
    wait(lambda: drv.find_element("id", "start").is_enabled(), 5, "Start enabled")
    drv.find_element("id", "start").click()


def points(drv, series: str) -> list[float]:
    return drv.execute_script(f"return Array.from(document.querySelectorAll('#chart g[data-series={series}] "
                              "circle.pt')).map(c => +c.dataset.value);")


def test_ui_streams_wipes_scrubs_charts_and_downloads(browser, tmp_path):
    why = have_opencl_pipeline()
    if why:
        pytest.skip(why)
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    from denoiser import Denoiser, DenoiserSettings
    from denoiser.io import read_exr, read_frame
    from tests.test_server_support import serve

    noisy, refs = write_sequence(tmp_path)
    shots = Shots(browser, tmp_path / "ui-sequence")
    with serve("--no-access-log", env={"SVGF_API_TOKEN": TOKEN}) as url:
        login(browser, url, TOKEN)
        wait(lambda: text(browser, "conn") == "connected", 10, "connected")
        shots("connected")
        t0 = time.monotonic()
        run_sequence(browser, noisy, refs)
        wait(lambda: text(browser, "progress-text") == f"{N} / {N} frames"
             and browser.find_element("id", "download").is_enabled(), 40, "every frame")
        assert error_text(browser) == ""
        wait(lambda: text(browser, "label-b") == "realtime", 5, "the viewer")
        shots("all_frames")
        t_run = time.monotonic() - t0

        # the wipe: a click on the viewer at 25% of its width moves it there
        viewer = browser.find_element("id", "viewer")
        ActionChains(browser).move_to_element_with_offset(viewer, -viewer.size["width"] // 4, 0).click().perform()
        wipe = float(browser.find_element("id", "wipe").get_attribute("value"))
        assert 20 < wipe < 30, wipe
        style = browser.find_element("id", "clip-b").get_attribute("style")
        assert re.search(r"inset\(0(px)? 0(px)? 0(px)? ([\d.]+)%\)", style).group(4) == f"{wipe:g}", style
        sel = browser.find_element("id", "layer-b")
        sel.find_element("css selector", "option[value=reference]").click()
        wait(lambda: text(browser, "label-b") == "reference", 5, "the reference layer")
        shots("wipe_noisy_vs_reference")

        # scrub: Home goes to the first frame, arrows step
        before = browser.find_element("id", "img-a").get_attribute("src")
        scrub = browser.find_element("id", "scrub")
        scrub.send_keys(Keys.HOME)
        wait(lambda: "(1/4)" in text(browser, "frame-text"), 5, "frame 1")
        wait(lambda: browser.find_element("id", "img-a").get_attribute("src") != before, 5, "frame 1's image")
        scrub.send_keys(Keys.ARROW_RIGHT)
        wait(lambda: "(2/4)" in text(browser, "frame-text"), 5, "frame 2")
        browser.find_element("id", "layer-a").find_element("css selector", "option[value=realtime]").click()
        browser.find_element("id", "exposure").send_keys(Keys.ARROW_RIGHT, Keys.ARROW_RIGHT)
        wait(lambda: text(browser, "exposure-text") == "+1 EV", 5, "exposure")
        wait(lambda: text(browser, "label-a") == "realtime", 5, "the realtime layer")
        shots("scrubbed_frame2_realtime_vs_reference_plus1ev")

        # the chart: one point per frame (temporal error from the second frame on)
        psnr, ms, temporal = points(browser, "psnr"), points(browser, "ms"), points(browser, "temporal")
        assert len(psnr) == N and len(ms) == N and len(temporal) == N - 1
        assert all(v > 0 for v in ms)

        # the download: the API's answers, zipped; they equal the library's output for the same frames
        browser.find_element("id", "download").click()
        zpath = browser.downloads / "denoised.zip"
        wait(lambda: zpath.exists() and not list(browser.downloads.glob("*.crdownload")), 15, "the download")
        shots("downloaded")
    with zipfile.ZipFile(zpath) as z:
        names = sorted(z.namelist())
        assert names == [f"denoised/{p.name}" for p in noisy]
        outs = [z.read(n) for n in names]
    den = Denoiser(W, H, DenoiserSettings())
    from denoiser import metrics
    from denoiser.io import read_color, tonemap

    for k, (p, data) in enumerate(zip(noisy, outs, strict=True)):
        lib = den.denoise(read_frame(p, index=k))
        ch = read_exr(io.BytesIO(data).getvalue())
        got = np.stack([ch["R"], ch["G"], ch["B"]], axis=-1)
        assert got.dtype == np.float16
        np.testing.assert_array_equal(got, lib.astype(np.float16), err_msg=f"frame {k}")
        # the page's PSNR (on its 8-bit previews) is the CLI's tonemapped PSNR to within quantisation
        ref = read_color(refs[k], final=True)
        want = metrics.psnr(tonemap(got.astype(np.float32)), tonemap(ref))
        assert abs(psnr[k] - want) < 0.3, (k, psnr[k], want)
    assert t_run < 40


# --- the page's own errors, on the fake engine ---------------------------------------------------
class HoldDenoiser(FakeDenoiser):
    """With ``SVGF_TEST_HOLD_AT=K``: frames with index >= K wait (20 s at most) in denoise()."""

    def denoise(self, frame):
        hold = os.environ.get("SVGF_TEST_HOLD_AT")
        if hold is not None and frame.index >= int(hold):
            time.sleep(20)
        return super().denoise(frame)


class HoldEngine(FakeEngine):
    def denoiser(self, width, height, settings, preset="realtime"):
        return HoldDenoiser(width, height, settings)


def _fake(port: int, **env):
    env = {"SVGF_HOST": "127.0.0.1", "SVGF_PORT": str(port), "SVGF_WARMUP": "0", "SVGF_API_TOKEN": TOKEN,
           "SVGF_LOG_LEVEL": "warning", **env}
    return _spawn([sys.executable, str(Path(__file__).resolve())], port, env, 30, "fake server")


def test_ui_errors_wrong_token_bad_file_server_restart(browser, tmp_path):
    noisy, _ = write_sequence(tmp_path, n=6, refs=False)
    bad = tmp_path / "bad" / "frame_0001.exr"
    bad.parent.mkdir()
    bad.write_bytes(b"this is not an EXR file")
    shots = Shots(browser, tmp_path / "ui-errors")
    port = free_port()
    with _fake(port, SVGF_TEST_HOLD_AT="3") as (url, proc, _log):
        login(browser, url, "wrong-token")
        msg = wait(lambda: error_text(browser), 10, "the 401")
        assert msg == ("401 unauthorized: Authorization: Bearer token not accepted (the server requires "
                       "SVGF_API_TOKEN)")
        shots("wrong_token")
        login(browser, url, TOKEN)  # still usable
        wait(lambda: text(browser, "conn") == "connected", 10, "connected")
        assert error_text(browser) == ""

        run_sequence(browser, [bad], None)
        msg = wait(lambda: error_text(browser), 10, "the bad file's error")
        assert msg.startswith("400 invalid_exr: body: not an OpenEXR file (23 bytes"), msg
        wait(lambda: browser.find_element("id", "start").is_enabled(), 5, "Start enabled again")
        shots("bad_file")

        run_sequence(browser, noisy, None)  # frames 0-2 run, frame 3 is held: the server dies under it
        wait(lambda: text(browser, "progress-text") == "3 / 6 frames", 15, "3 frames")
        time.sleep(0.3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        msg = wait(lambda: error_text(browser), 10, "the lost server's error")
        assert msg.startswith("unreachable: cannot reach the server"), msg
        wait(lambda: browser.find_element("id", "start").is_enabled(), 5, "Start enabled after the loss")
        shots("server_lost_mid_sequence")
    with _fake(port) as (url, proc, _log):  # the server is back (a new instance): Start runs it all again
        browser.find_element("id", "start").click()
        wait(lambda: text(browser, "progress-text") == "6 / 6 frames"
             and browser.find_element("id", "download").is_enabled(), 20, "every frame after the restart")
        assert error_text(browser) == ""
        assert len(points(browser, "ms")) == 6
        shots("after_restart")


if __name__ == "__main__":  # the fake server of the error test
    import logging

    from server.config import ServerConfig
    from server.serve import run

    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    run(ServerConfig.from_env(), access_log=False, engine=HoldEngine())
