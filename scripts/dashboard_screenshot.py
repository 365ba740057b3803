"""Regenerate docs/dashboard.png: record a short `sanav sim` run, serve it with rerun's web viewer on
127.0.0.1, and screenshot the viewer with headless Chromium (Debian package `chromium`) over the DevTools
protocol. Usage: python scripts/dashboard_screenshot.py [OUT.png]
"""

from __future__ import annotations

import asyncio
import base64
import json
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import websockets

VIEWER = "http://127.0.0.1:9090?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy&renderer=webgl"
DEVTOOLS_PORT = 9333


async def _capture(ws_url: str, out: Path, wait_s: float) -> None:
    async with websockets.connect(ws_url, max_size=50_000_000) as ws:
        await ws.send(json.dumps({"id": 1, "method": "Page.navigate", "params": {"url": VIEWER}}))
        await asyncio.sleep(wait_s)  # the viewer's wasm bundle loads, then it streams the recording
        await ws.send(json.dumps({"id": 2, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
        while True:
            message = json.loads(await ws.recv())
            if message.get("id") == 2:
                out.write_bytes(base64.b64decode(message["result"]["data"]))
                return


def main(out: Path) -> None:
    if shutil.which("chromium") is None:
        sys.exit("needs Debian's chromium: apt-get install chromium")
    work = Path(tempfile.mkdtemp(prefix="sanav-shot-"))
    record = work / "demo.rrd"
    subprocess.run([sys.executable, "-m", "robot.cli", "sim", "--scenario", "dynamic8", "--episodes", "2", "--seed", "3",
                    "--record", str(record)], check=True)
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    viewer = subprocess.Popen([rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", "9090",
                               "--renderer", "webgl", str(record)])
    browser = subprocess.Popen(
        ["chromium", "--headless=new", "--no-sandbox", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run", "--disable-quic", f"--user-data-dir={work / 'chromium'}",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1600,1000",
         f"--remote-debugging-port={DEVTOOLS_PORT}", "--remote-debugging-address=127.0.0.1", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(100):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{DEVTOOLS_PORT}/json"))
                break
            except OSError:
                time.sleep(0.2)
        page = next(t for t in tabs if t["type"] == "page")
        asyncio.run(_capture(page["webSocketDebuggerUrl"], out, wait_s=45.0))
        print(f"wrote {out}")
    finally:
        browser.terminate()
        viewer.terminate()


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/dashboard.png"))
