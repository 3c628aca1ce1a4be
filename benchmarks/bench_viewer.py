"""The web viewer in a real browser: time from a drop (or a sample pick) to the first result on
screen, and the README's screenshot.

Starts ``evpr serve`` on the demo's artifacts (``make demo`` builds them) with its dataset,
drives Debian's Chromium with Playwright, and for ``--repeats`` rounds times

- drop -> result: a real recording (default ``../shared/real-events``' 640x480 EVT 2.0 file,
  2 MB) dropped on the page: upload, decode, the last 25 ms window, ``/localize``, the frame
  and the estimate drawn (thumbnails load after; timed separately);
- sample -> result: a dataset sample picked from the list;

then prints min / median / max of each. ``--screenshot PATH`` also writes a small PNG of the
page after a sample (palette-quantised, for the README).

    .venv/bin/python benchmarks/bench_viewer.py [--repeats 5] [--screenshot docs/viewer.png]
"""

from __future__ import annotations

import argparse
import base64
import shutil
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DROP_JS = """([b64, name]) => {
    const bytes = Uint8Array.from(atob(b64), c => c.charCodeAt(0));
    const dt = new DataTransfer();
    dt.items.add(new File([bytes], name));
    return dt;
}"""
THUMBS_JS = (
    "[...document.querySelectorAll('#matches img')].every(i => i.complete && i.naturalWidth > 0)"
)


def _quantise(src: Path, dst: Path, colours: int = 256) -> None:
    from PIL import Image

    img = Image.open(src).convert("RGB")
    img.quantize(colours, method=Image.Quantize.FASTOCTREE).save(dst, optimize=True)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--demo", type=Path, default=REPO / "demo", help="make demo's output folder")
    ap.add_argument(
        "--recording",
        type=Path,
        default=REPO.parent / "shared/real-events/evt2_sparklers_gen3_640x480.raw",
    )
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--screenshot", type=Path, help="write the README's PNG here")
    ap.add_argument(
        "--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser")
    )
    args = ap.parse_args()
    if not args.chromium:
        raise SystemExit("no Chromium: apt-get install chromium")
    from playwright.sync_api import sync_playwright

    from service.runner import start_server

    demo = args.demo
    extra = ["--dataset", str(demo / "data")]
    data = base64.b64encode(args.recording.read_bytes()).decode()
    times: dict[str, list[float]] = {
        "drop -> result": [],
        "drop -> thumbnails": [],
        "sample -> result": [],
    }
    with (
        start_server(demo / "index", demo / "models", extra_args=extra, timeout_s=120) as srv,
        sync_playwright() as p,
    ):
        browser = p.chromium.launch(executable_path=args.chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1300, "height": 900})
        for i in range(args.repeats):
            page.goto(srv.url + "/ui")
            page.wait_for_selector("body[data-state=ready]", timeout=30_000)
            dt = page.evaluate_handle(DROP_JS, [data, args.recording.name])
            t0 = time.perf_counter()
            page.dispatch_event("#drop", "drop", {"dataTransfer": dt})
            page.wait_for_selector("body[data-state=result]", timeout=30_000)
            times["drop -> result"].append(time.perf_counter() - t0)
            page.wait_for_function(THUMBS_JS, timeout=30_000)
            times["drop -> thumbnails"].append(time.perf_counter() - t0)
            page.goto(srv.url + "/ui")
            page.wait_for_selector("body[data-state=ready]", timeout=30_000)
            t0 = time.perf_counter()
            page.select_option("#sample", index=1 + (7 * i) % 40)
            page.wait_for_selector("body[data-state=result]", timeout=30_000)
            times["sample -> result"].append(time.perf_counter() - t0)
        if args.screenshot:
            page.goto(srv.url + "/ui")
            page.wait_for_selector("body[data-state=ready]", timeout=30_000)
            page.select_option("#sample", index=12)
            page.wait_for_selector("body[data-state=result]", timeout=30_000)
            page.wait_for_function(THUMBS_JS, timeout=30_000)
            raw = args.screenshot.with_suffix(".raw.png")
            page.screenshot(path=str(raw), full_page=True)
            _quantise(raw, args.screenshot)
            raw.unlink()
            print(f"wrote {args.screenshot} ({args.screenshot.stat().st_size / 1024:.0f} KiB)")
        browser.close()
    print(
        f"\nviewer on {demo} (Chromium headless), {args.repeats} rounds; recording {args.recording.name}\n"
    )
    print("| step | min s | median s | max s |")
    print("|---|---:|---:|---:|")
    for name, v in times.items():
        print(f"| {name} | {min(v):.3f} | {statistics.median(v):.3f} | {max(v):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
