"""The built-in status page in a real browser (issue 14): headless Chromium against a real `ascore serve`.

Starts the server on loopback with both bundled demo scenes and a query token, answers real RedKitchen frames, then
drives Debian's Chromium through Playwright:

1. a fresh tab gets the token form (the data follows the query token), refuses a wrong token, takes the right one;
2. a tab holding the token renders the scenes (names, a non-zero answered count, a request rate), plots the mapping
   cameras and the recent positions from above, and has no console error and no uncaught exception; a photo
   picked in the form gets its intrinsics from its EXIF focal length (sensor resolution, and the 35 mm
   equivalent), is localized, and its position appears on the plan at the next refresh;
3. a screenshot of that tab goes to --out (not committed; README, "Status page").

Fails (exit 1) with the checks that did not hold.

    python tests/browser_check.py --ascore target/release/ascore --chromium /usr/bin/chromium --out shots/
"""

from __future__ import annotations

import argparse
import io
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

from loopback import Checks, demo_scenes, frame_jpeg, localize, start_server, stop
from PIL import Image
from PIL.TiffImagePlugin import IFDRational
from playwright.sync_api import Error as PlaywrightError
from playwright.sync_api import expect, sync_playwright

QUERY_TOKEN = "browser-check-query-token"
AUTH = {"Authorization": f"Bearer {QUERY_TOKEN}"}
# Held-out demo frames (README): the dense scene answers twelve, the sparse one three.
DENSE_FRAMES = [60 + 10 * i for i in range(4)] + [460 + 10 * i for i in range(4)] + [860 + 10 * i for i in range(4)]
SPARSE_FRAMES = [260, 660, 880]
# The flags of a headless Chromium in a closed network (no background connections, no sandbox as root).
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
POLL_S = 2.0  # the page's refresh interval (app.js POLL_MS)


def jpeg_with_exif(number: int, tags: dict[int, object]) -> bytes:
    """A RedKitchen frame re-saved with Exif IFD `tags` (tag number -> value)."""
    image = Image.open(io.BytesIO(frame_jpeg(number)))
    exif = Image.Exif()
    exif.get_ifd(0x8769).update(tags)
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=95, exif=exif.tobytes())
    return out.getvalue()


def token_flow(browser, url: str, checks: Checks) -> None:
    """A tab without the token: the form, a refusal, then the data."""
    page = browser.new_page()
    console = []
    page.on("console", lambda m: console.append((m.type, m.text)))
    page.goto(url)
    page.wait_for_selector("#token-panel:not([hidden])", timeout=10_000)
    checks.check(page.is_hidden("#main"), "without the token the page shows the token form and no data")
    page.fill("#token", "not-the-token-at-all")
    page.click("#token-form button")
    page.wait_for_selector("#token-error:not(:empty)", timeout=10_000)
    checks.check("refused" in page.text_content("#token-error"), "a wrong token is refused")
    page.fill("#token", QUERY_TOKEN)
    page.click("#token-form button")
    page.wait_for_selector("#main:not([hidden])", timeout=10_000)
    checks.check(page.is_hidden("#token-panel"), "the right token shows the data")
    errors = [text for kind, text in console if kind == "error"]
    # Chromium logs every 4xx fetch as a console error: here only the two 401s of the token flow may appear.
    checks.check(
        len(errors) == 2 and all("401" in e for e in errors), f"console errors are the two 401s only: {errors}"
    )
    page.close()


def status_page(browser, url: str, out: Path, checks: Checks) -> None:
    context = browser.new_context(viewport={"width": 1200, "height": 1100})
    context.add_init_script(f"sessionStorage.setItem('ascore-query-token', {json.dumps(QUERY_TOKEN)})")
    page = context.new_page()
    console, exceptions = [], []
    page.on("console", lambda m: console.append((m.type, m.text)))
    page.on("pageerror", lambda e: exceptions.append(str(e)))
    page.goto(url)
    page.wait_for_selector("#scenes tbody tr", timeout=10_000)
    names = page.eval_on_selector_all("#scenes tbody tr", "rows => rows.map(r => r.dataset.scene)")
    checks.check(sorted(names) == ["redkitchen", "redkitchen-sparse"], f"both scenes are listed: {names}")
    answered = int(page.text_content('tr[data-scene="redkitchen"] [data-field="answered"]'))
    checks.check(answered == len(DENSE_FRAMES), f"the dense scene shows {answered} answered queries")
    sparse = int(page.text_content('tr[data-scene="redkitchen-sparse"] [data-field="answered"]'))
    checks.check(sparse == len(SPARSE_FRAMES), f"the sparse scene shows {sparse} answered queries")
    latency = page.text_content('tr[data-scene="redkitchen"] [data-field="latency"]')
    checks.check(latency.endswith(" ms") and latency.count("/") == 2, f"latency percentiles shown: {latency!r}")
    accuracy = page.text_content('tr[data-scene="redkitchen"] [data-field="accuracy"]')
    checks.check("17.7 cm" in accuracy, f"the contract's accuracy is shown: {accuracy!r}")
    plan = 'figure[data-scene="redkitchen"] svg'
    mapping = page.eval_on_selector_all(f"{plan} circle.mapping", "c => c.length")
    recent = page.eval_on_selector_all(f"{plan} circle.recent", "c => c.length")
    checks.check(mapping == 200, f"the dense plan draws its 200 mapping cameras ({mapping})")
    checks.check(recent >= 9, f"the dense plan draws the localized positions ({recent} of {len(DENSE_FRAMES)})")
    inside = page.eval_on_selector_all(
        f"{plan} circle.recent",
        "cs => cs.every(c => { const x = +c.getAttribute('cx'), y = +c.getAttribute('cy');"
        " return x >= 0 && x <= 320 && y >= 0 && y <= 320; })",
    )
    checks.check(inside, "every plotted position is inside the plan")
    # A rate needs two refreshes.
    page.wait_for_timeout(POLL_S * 1000 * 1.5)
    rate = page.text_content('tr[data-scene="redkitchen"] [data-field="rate"]')
    checks.check(rate.endswith(" /s"), f"a request rate is shown after two refreshes: {rate!r}")

    # The form: intrinsics from EXIF (sensor resolution: 5.25 mm at 1000 px/cm of a 640 px wide sensor: 525 px),
    # then the 35 mm equivalent (28 mm over the 43.27 mm diagonal of 36 x 24 mm film: 517.7 px on 800 px).
    photos = out / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    by_sensor = photos / "frame-000480-exif-sensor.jpg"
    by_sensor.write_bytes(
        jpeg_with_exif(
            480, {0x920A: IFDRational(525, 100), 0xA20E: IFDRational(1000, 1), 0xA210: 3, 0xA002: 640, 0xA003: 480}
        )
    )
    by_35mm = photos / "frame-000480-exif-35mm.jpg"
    by_35mm.write_bytes(jpeg_with_exif(480, {0xA405: 28}))
    page.select_option("#scene", "redkitchen")
    page.set_input_files("#photo", str(by_35mm))
    # Locator waits run in Playwright's own world: the page's CSP (no eval) holds for the page's code only.
    expect(page.locator("#fx")).not_to_have_value("", timeout=10_000)
    fx_35mm = float(page.input_value("#fx"))
    expected = 28 * math.hypot(640, 480) / math.hypot(36, 24)
    checks.check(abs(fx_35mm - expected) < 0.1, f"fx from the 35 mm equivalent: {fx_35mm} (expected {expected:.1f})")
    page.set_input_files("#photo", str(by_sensor))
    expect(page.locator("#fx")).to_have_value("525.0", timeout=10_000)
    fields = [page.input_value(f"#{f}") for f in ("fx", "fy", "cx", "cy")]
    checks.check(fields == ["525.0", "525.0", "320.0", "240.0"], f"intrinsics from EXIF and the size: {fields}")
    page.click("#localize-button")
    page.wait_for_selector("#answer p", timeout=30_000)
    answer = page.text_content("#answer p")
    checks.check(answer.startswith("Localized"), f"the photo is localized from the browser: {answer!r}")
    expect(page.locator(f"{plan} circle.recent")).to_have_count(recent + 1, timeout=POLL_S * 3000)
    checks.check(True, "its position is on the plan at the next refresh")
    out.mkdir(parents=True, exist_ok=True)
    shot = out / "status-page.png"
    page.screenshot(path=str(shot), full_page=True)
    checks.check(shot.stat().st_size > 10_000, f"screenshot {shot} ({shot.stat().st_size} bytes)")
    errors = [text for kind, text in console if kind == "error"]
    checks.check(not errors, f"no console errors: {errors}")
    checks.check(not exceptions, f"no uncaught exceptions: {exceptions}")
    context.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ascore", type=Path, required=True)
    parser.add_argument("--chromium", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True, help="folder for the screenshot and the photos used")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="ascore-browser-"))
    processes = []
    checks = Checks()
    try:
        scenes = demo_scenes(work / "scenes")
        server, address = start_server(args.ascore, scenes, {"ASCORE_QUERY_TOKEN": QUERY_TOKEN})
        processes.append(server)
        statuses = [localize(address, "redkitchen", frame_jpeg(n), headers=AUTH) for n in DENSE_FRAMES]
        statuses += [localize(address, "redkitchen-sparse", frame_jpeg(n), headers=AUTH) for n in SPARSE_FRAMES]
        checks.check(set(statuses) == {200}, f"{len(statuses)} queries answered before the page opens")
        url = f"http://{address}/"
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(args.chromium), args=CHROMIUM_ARGS)
            try:
                token_flow(browser, url, checks)
                status_page(browser, url, args.out, checks)
            finally:
                browser.close()
    except PlaywrightError as error:  # a timeout waiting for the page is a failed check, reported as one
        checks.check(False, f"{type(error).__name__}: {error}")
    finally:
        stop(processes)
        shutil.rmtree(work, ignore_errors=True)
    return checks.verdict("status page", "the status page renders the server's state in Chromium")


if __name__ == "__main__":
    sys.exit(main())
