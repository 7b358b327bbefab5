"""Headless Chromium driven over the Chrome DevTools protocol (a small client on the
`websockets` package): load a page, read what it shows."""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import subprocess
import threading
import time
import urllib.request

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PAGE_WAIT_S = 120.0   # how long the browser may take on a busy machine before a test gives up


class DevTools:
    """A minimal Chrome DevTools protocol client over the `websockets` package (sync API)."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, **params):
        self.next_id += 1
        my_id = self.next_id
        self.ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r["result"].get("value")

    def errors(self) -> list[str]:
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e.get("method") == "Runtime.exceptionThrown":
                out.append(json.dumps(p["exceptionDetails"])[:300])
            elif e.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(json.dumps(p.get("args"))[:300])
            elif e.get("method") == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(p["entry"].get("text", "") + " " + p["entry"].get("url", ""))
        return out


@contextlib.contextmanager
def chromium(tmp_path):
    args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-extensions",
            f"--user-data-dir={tmp_path / 'profile'}", "--remote-debugging-port=0",
            "about:blank"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + PAGE_WAIT_S
        port = None
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            port = int(m.group(1)) if m else None
        assert port is not None, f"chromium did not start its DevTools server (exit {proc.poll()})"
        threading.Thread(target=proc.stderr.read, daemon=True).start()   # keep its pipe drained
        pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30).read())
        page = next(p for p in pages if p["type"] == "page")
        from websockets.sync.client import connect

        with connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30) as ws:
            yield DevTools(ws)
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# What the status page shows, read from its DOM: each card's <dl> as {term: text}, the cycles
# table's rows, the events, the map's marks and the layout's widths.
READ_PAGE_JS = """(() => {
  const dl = (id) => Object.fromEntries([...document.querySelectorAll('#' + id + ' dt')]
    .map((dt) => [dt.textContent, dt.nextElementSibling.textContent]));
  const shown = (e) => e.checkVisibility({contentVisibilityAuto: true});
  const table = document.getElementById('cycles');
  return {
    view: window.driftnavView, link: dl('link'), autopilot: dl('autopilot'), vehicle: dl('vehicle'),
    estimate: dl('estimate'), internals: dl('internals'),
    internals_open: document.getElementById('internals-toggle').open,
    internals_shown: shown(document.getElementById('internals')),
    link_class: document.querySelector('#link dd').className,
    rows: [...table.querySelectorAll('tbody tr')].map((tr) => [...tr.cells].filter(shown).map((td) => td.textContent)),
    events: [...document.querySelectorAll('#events li')].map((li) => li.textContent),
    vehicle_marker: document.querySelectorAll('#vehicle-marker circle').length,
    map_caption: (document.getElementById('map-caption') || {}).textContent || null,
    speed_scale: document.getElementById('speed-scale').textContent,
    cycle_labels: [...document.querySelectorAll('#map .cycle-label')].map((e) => e.textContent),
    widths: {page: document.documentElement.scrollWidth, window: window.innerWidth,
             table: table.scrollWidth, table_box: table.parentElement.clientWidth},
  };
})()"""


def open_page(tools: DevTools, url: str, width_px: int, min_updates: int = 2) -> None:
    """Load `url` at `width_px` (a phone's layout when narrow) and wait until the page has drawn
    the agent's state `min_updates` times."""
    for domain in ("Runtime", "Log", "Page"):
        tools.call(f"{domain}.enable")
    tools.call("Emulation.setDeviceMetricsOverride", width=width_px, height=844, deviceScaleFactor=1,
               mobile=width_px < 600)
    tools.call("Page.navigate", url=url)
    wait_updates(tools, min_updates)


def wait_updates(tools: DevTools, more: int) -> dict:
    """Wait until the page has redrawn `more` more times (it polls api/state); its view counters."""
    first = view = None
    deadline = time.monotonic() + PAGE_WAIT_S
    while time.monotonic() < deadline:
        raw = tools.evaluate("window.driftnavView && JSON.stringify(window.driftnavView)")
        view = json.loads(raw) if raw else None
        if view is not None:
            first = view["updates"] if first is None else first
            if view["updates"] >= first + more:
                return view
        time.sleep(0.2)
    raise AssertionError(f"the page did not redraw {more} times within {PAGE_WAIT_S} s (view: {view})")


def read_page(tools: DevTools) -> dict:
    return tools.evaluate(READ_PAGE_JS)
