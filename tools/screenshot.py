"""Headless-Chromium screenshot of the app: start `ivf app`, open the page, click Run, wait for the run to
finish (and the embedded Rerun viewer to draw), save a PNG. Not part of the test suite.

usage: .venv/bin/python tools/screenshot.py OUT.png [--port 7861] [--timeout 240] [--settle 20]
           [--width 1400] [--height 2400] [--no-run] [--app-args "--size small"]

Needs Chromium (Debian: apt-get install -y chromium). Chromium is driven through the DevTools protocol with
`websockets` (no selenium). Both Chromium and the app are started in their own process groups and stopped
by those ids at the end.
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# a tab's own button first (Gradio also renders each tab label as a hidden-away copy for its overflow menu),
# else the first visible button with this label
CLICK = ("(()=>{const c=[...document.querySelectorAll('button')].filter(b=>b.innerText.trim()===%s);"
         "const b=c.find(b=>b.getAttribute('role')==='tab')||c.find(b=>b.offsetParent!==null);"
         "if(!b) return 'no such button'; b.click(); return 'clicked'})()")
CLICK_RUN = CLICK % "'Run'"
PAGE_TEXT = "document.body ? document.body.innerText : ''"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            urllib.request.urlopen(url, timeout=2).read(64)
            return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"{url} did not answer within {timeout_s:.0f} s")


def stop_group(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def find_chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    raise SystemExit("Chromium not found: apt-get install -y chromium")


def start_chromium(args) -> tuple[subprocess.Popen, str, int]:
    """Headless Chromium with a fresh profile and a DevTools port: (process, profile dir, port)."""
    profile = tempfile.mkdtemp(prefix="ivf-chromium-")
    port = free_port()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
             f"--remote-debugging-port={port}", f"--window-size={args.width},{args.height}", "--hide-scrollbars",
             "about:blank"]
    chrome = subprocess.Popen([find_chromium(), *flags], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    return chrome, profile, port


async def shoot(url: str, out: Path, args) -> dict:
    import websockets

    chrome, profile, port = start_chromium(args)
    info: dict = {}
    try:
        page = None
        for _ in range(150):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2))
                page = next(t for t in tabs if t["type"] == "page")
                break
            except (OSError, StopIteration, ValueError):
                time.sleep(0.2)
        if page is None:
            raise RuntimeError("Chromium's DevTools endpoint did not come up")
        async with websockets.connect(page["webSocketDebuggerUrl"], max_size=2 ** 28) as ws:
            counter = 0

            async def call(method: str, **params):
                nonlocal counter
                counter += 1
                my_id = counter
                await ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
                while True:
                    msg = json.loads(await ws.recv())
                    if msg.get("id") == my_id:
                        return msg.get("result", msg)

            async def evaluate(expr: str):
                r = await call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
                return r.get("result", {}).get("value")

            await call("Page.enable")
            await call("Runtime.enable")
            await call("Emulation.setDeviceMetricsOverride", width=args.width, height=args.height,
                       deviceScaleFactor=1, mobile=False)
            await call("Page.navigate", url=url)
            end = time.monotonic() + 60
            while time.monotonic() < end and "Run" not in (await evaluate(PAGE_TEXT) or ""):
                await asyncio.sleep(0.5)
            await asyncio.sleep(3)  # let the preview (demo.load) fill the left image
            if not args.no_run:
                for attempt in ("run", "cached") if args.rerun else ("run",):
                    if attempt == "cached":
                        await asyncio.sleep(args.rerun_after)
                    info[f"{attempt}_click"] = await evaluate(CLICK_RUN)
                    info[attempt] = await _watch_run(evaluate, args.timeout)
                info["run_s"] = info["run"]["done_s"]
            if args.viser:  # this browser's own viser panel (run picker, confidence filter) instead of the page
                await call("Page.navigate", url=args.viser)
                await asyncio.sleep(args.settle)
                info["viser_text"] = " | ".join((await evaluate(PAGE_TEXT) or "").split("\n")[:40])[:600]
                args.settle = 0
            for label in args.click_after:  # e.g. a tab, or the button that loads the Rerun viewer
                info.setdefault("clicked", []).append(await evaluate(CLICK % json.dumps(label)))
                await asyncio.sleep(2)
            await asyncio.sleep(args.settle)  # the Rerun wasm viewer and SwiftShader need a few seconds
            text = await evaluate(PAGE_TEXT) or ""
            info["status"] = next((ln for ln in text.splitlines() if "done in" in ln or "Error" in ln), "")[:200]
            info["canvases"] = await evaluate("document.querySelectorAll('canvas').length")
            shot = await call("Page.captureScreenshot", format="png")
            out.write_bytes(base64.b64decode(shot["data"]))
    finally:
        stop_group(chrome)
        shutil.rmtree(profile, ignore_errors=True)
    return info


# the status line of a finished run (compared with the one before: a run shown again keeps its run id)
DONE = re.compile(r"done in [0-9.]+ s · run [^\n]*")
# what the page shows as a run goes on (status line, gallery captions) -> the moment it first appears
MILESTONES = {"sgbm_disparity_s": "sgbm · EPE", "ivf_iteration_s": "ivf: iteration",
              "ivf_disparity_s": "ivf · EPE"}


async def _watch_run(evaluate, timeout_s: float, poll_s: float = 0.1) -> dict:
    """Seconds from the Run click until each MILESTONES text is on the page, and until 'done in' is."""
    t0 = time.monotonic()
    seen: dict = {}
    before = await evaluate(PAGE_TEXT) or ""
    old_done = DONE.findall(before)
    while time.monotonic() - t0 < timeout_s:
        text = await evaluate(PAGE_TEXT) or ""
        for key, needle in MILESTONES.items():
            if key not in seen and needle in text and needle not in before:
                seen[key] = round(time.monotonic() - t0, 2)
                line = next((ln for ln in text.splitlines() if needle in ln), "")
                server = re.search(r"\(([0-9.]+) s\)", line)  # the server's own elapsed time in the status
                if server:
                    seen[key.replace("_s", "_server_s")] = float(server.group(1))
        if DONE.findall(text) != old_done or "Error" in text:
            break
        await asyncio.sleep(poll_s)
    seen["done_s"] = round(time.monotonic() - t0, 2)
    return seen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--port", type=int, default=0, help="page port (default: a free one)")
    ap.add_argument("--timeout", type=float, default=240, help="seconds to wait for the run to finish")
    ap.add_argument("--settle", type=float, default=20, help="seconds to wait after the run before the shot")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=2400)
    ap.add_argument("--no-run", action="store_true", help="shoot the page without pressing Run")
    ap.add_argument("--app-args", default="", help="extra `ivf app` options")
    ap.add_argument("--viser", action="store_true", help="after the run, shoot the viser view (its own URL)")
    ap.add_argument("--rerun", action="store_true", help="press Run a second time (a cached re-run) and time it")
    ap.add_argument("--rerun-after", type=float, default=0.0, metavar="S",
                    help="seconds to wait after the first run's 'done' before pressing Run again (default 0)")
    ap.add_argument("--warmup", action="store_true", help="one run through the API first (k = 2): time a warm run")
    ap.add_argument("--click-after", action="append", default=[], metavar="LABEL",
                    help="after the run, click the button or tab with this label (repeatable, in order)")
    args = ap.parse_args(argv)

    port, viser_port = args.port or free_port(), free_port()
    args.viser = f"http://127.0.0.1:{viser_port}/" if args.viser else None
    cmd = [sys.executable, "-m", "ivf.cli", "app", "--port", str(port), "--viser-port", str(viser_port),
           "--rerun-port", str(free_port()), "--rerun-web-port", str(free_port()), *shlex.split(args.app_args)]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    app = subprocess.Popen(cmd, cwd=REPO, env=env, start_new_session=True)
    try:
        url = f"http://127.0.0.1:{port}/"
        wait_http(url, 120)
        if args.warmup:  # build and warm the models on other settings (k = 2), so the timed run is warm, not cached
            import gradio_client

            gradio_client.Client(url, verbose=False).predict(
                "bundled pair", None, None, None, None, None, factor=2, color="gray", blur=0, noise=0, jpeg=0,
                models=["sgbm", "ivf"], iters=8, phase2=4, probe_text="", cases=True, api_name="/run")
        info = asyncio.run(shoot(url, args.out, args))
    finally:
        stop_group(app)
    print(json.dumps({"png": str(args.out), **info}))
    return 0 if args.out.is_file() else 1


if __name__ == "__main__":
    sys.exit(main())
