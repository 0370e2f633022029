"""Drive headless Chromium from tests through the DevTools protocol over a pipe (stdlib only).

Chromium is started with `--remote-debugging-pipe`: it reads protocol messages (JSON, each ended
by a NUL byte) from its fd 3 and writes replies and events to its fd 4. No websocket package, no
network port. We attach to the page target, navigate to file:// URLs, wait for the load event,
evaluate a check script (every <img> decoded with naturalWidth > 0, lazy images forced to load),
collect console errors, uncaught exceptions and failed loads (Log / Runtime events, which include
CSP violations and missing files), and take screenshots.

`find_or_install_chromium()` looks for a Chromium binary and, when running as root on Debian/Ubuntu,
installs the `chromium` package (apt-get update && apt-get install -y chromium) with a timeout.
"""
from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

BROWSER_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

CHECK_JS = r"""
(async () => {
  const imgs = Array.from(document.images);
  imgs.forEach(i => { i.loading = 'eager'; });
  const wait = i => (i.complete && i.naturalWidth > 0) ? Promise.resolve() : new Promise(r => {
    i.addEventListener('load', r); i.addEventListener('error', r); setTimeout(r, 15000);
    if (i.complete) r();
  });
  await Promise.all(imgs.map(wait));
  await Promise.all(imgs.map(i => i.decode ? i.decode().catch(() => null) : null));
  return {
    images: imgs.length,
    broken: imgs.filter(i => !(i.naturalWidth > 0)).map(i => i.getAttribute('src')),
    title: document.title,
    text: document.body ? document.body.innerText : '',
    links: Array.from(document.querySelectorAll('a[href]')).map(a => a.getAttribute('href')),
    scripts: document.scripts.length,
  };
})()
"""


# The QA index's buildings table sorted by its "views" column, ascending then descending (a click
# on the header each): the values in each order, the milliseconds each sort took, the row count.
SORT_BY_VIEWS_JS = r"""
(() => {
  const t = document.querySelector('#buildings + table, h2#buildings ~ table');
  const col = Array.from(t.tHead.rows[0].cells).findIndex(c => c.textContent.trim() === 'views');
  const vals = () => Array.from(t.tBodies[0].rows).map(r => parseFloat(r.cells[col].dataset.v));
  const t0 = performance.now();
  t.tHead.rows[0].cells[col].click();
  const asc = vals(), t1 = performance.now();
  t.tHead.rows[0].cells[col].click();
  const desc = vals(), t2 = performance.now();
  return {asc: asc, desc: desc, asc_ms: t1 - t0, desc_ms: t2 - t1, rows: asc.length};
})()
"""

def find_or_install_chromium(timeout_s: float = 900) -> tuple[str | None, str]:
    """(path to a Chromium binary, "") or (None, why not)."""
    for name in BROWSER_NAMES:
        p = shutil.which(name)
        if p:
            return p, ""
    if os.name != "posix" or os.geteuid() != 0:
        return None, "chromium is not installed and the tests do not run as root (cannot apt-get install it)"
    if not shutil.which("apt-get"):
        return None, "chromium is not installed and there is no apt-get to install it"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    deadline = time.time() + timeout_s
    for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "--no-install-recommends", "chromium"]):
        try:
            r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=max(10, deadline - time.time()))
        except subprocess.TimeoutExpired:
            return None, f"`{' '.join(cmd)}` timed out"
        if r.returncode != 0:
            tail = (r.stderr or r.stdout).strip().splitlines()[-3:]
            return None, f"`{' '.join(cmd)}` failed (exit {r.returncode}): {' | '.join(tail)}"
    for name in BROWSER_NAMES:
        p = shutil.which(name)
        if p:
            return p, ""
    return None, "apt-get install chromium succeeded but no chromium binary is on PATH"


def _high_fd(fd: int) -> int:
    new = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return new


class Browser:
    """One headless Chromium with one page, controlled over the DevTools pipe."""

    def __init__(self, exe: str, profile_dir: Path, timeout: float = 60.0, width: int = 1400, height: int = 900):
        self.timeout = timeout
        self._next = 0
        self._replies: dict[int, dict] = {}
        self._cv = threading.Condition()
        self.events: list[dict] = []
        to_child_r, to_child_w = (_high_fd(fd) for fd in os.pipe())
        from_child_r, from_child_w = (_high_fd(fd) for fd in os.pipe())
        args = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", "--no-default-browser-check",
                "--disable-extensions", "--mute-audio", f"--user-data-dir={profile_dir}",
                "--remote-debugging-pipe", f"--window-size={width},{height}", "about:blank"]
        self.log_path = Path(profile_dir).with_suffix(".log")
        self._log = open(self.log_path, "wb")
        shell = (f'exec "$@" 3<&{to_child_r} 4>&{from_child_w} {to_child_r}<&- {from_child_w}>&-')
        self.proc = subprocess.Popen(["bash", "-c", shell, "chromium", *args], pass_fds=(to_child_r, from_child_w),
                                     stdin=subprocess.DEVNULL, stdout=self._log, stderr=self._log,
                                     start_new_session=True)
        os.close(to_child_r)
        os.close(from_child_w)
        self._w = os.fdopen(to_child_w, "wb", buffering=0)
        self._r = os.fdopen(from_child_r, "rb", buffering=0)
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()
        self.session = self._attach()
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable")
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    # ---- protocol
    def _read_loop(self) -> None:
        buf = b""
        while True:
            try:
                data = self._r.read(65536)
            except OSError:
                data = b""
            if not data:
                with self._cv:
                    self._closed = True
                    self._cv.notify_all()
                return
            buf += data
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                try:
                    msg = json.loads(raw)
                except ValueError:
                    continue
                with self._cv:
                    if "id" in msg:
                        self._replies[msg["id"]] = msg
                    else:
                        self.events.append(msg)
                    self._cv.notify_all()

    _closed = False

    def call(self, method: str, params: dict | None = None, session: str | None = "page",
             timeout: float | None = None) -> dict:
        self._next += 1
        mid = self._next
        msg = {"id": mid, "method": method, "params": params or {}}
        sid = self.session if session == "page" else session
        if sid:
            msg["sessionId"] = sid
        self._w.write(json.dumps(msg).encode() + b"\0")
        deadline = time.time() + (timeout or self.timeout)
        with self._cv:
            while mid not in self._replies:
                if self._closed:
                    raise RuntimeError(f"chromium exited during {method} (log: {self.log_path})")
                left = deadline - time.time()
                if left <= 0:
                    raise TimeoutError(f"chromium: no reply to {method} within {timeout or self.timeout:g} s")
                self._cv.wait(left)
            reply = self._replies.pop(mid)
        if "error" in reply:
            raise RuntimeError(f"chromium: {method} failed: {reply['error']}")
        return reply.get("result", {})

    def _attach(self) -> str:
        deadline = time.time() + self.timeout
        while True:
            targets = self.call("Target.getTargets", session=None)["targetInfos"]
            pages = [t for t in targets if t.get("type") == "page"]
            if pages:
                break
            if time.time() > deadline:
                tid = self.call("Target.createTarget", {"url": "about:blank"}, session=None)["targetId"]
                pages = [{"targetId": tid}]
                break
            time.sleep(0.1)
        return self.call("Target.attachToTarget", {"targetId": pages[0]["targetId"], "flatten": True},
                         session=None)["sessionId"]

    def _wait_event(self, method: str, since: int, timeout: float) -> dict:
        deadline = time.time() + timeout
        with self._cv:
            while True:
                for ev in self.events[since:]:
                    if ev.get("method") == method and ev.get("sessionId") == self.session:
                        return ev
                left = deadline - time.time()
                if left <= 0 or self._closed:
                    raise TimeoutError(f"chromium: no {method} within {timeout:g} s")
                self._cv.wait(left)

    # ---- high level
    def open(self, url: str) -> dict:
        """Navigate, wait for load, run CHECK_JS. Returns its result plus 'errors' (console errors,
        exceptions, failed loads seen while this page was open)."""
        with self._cv:
            start = len(self.events)
        self.call("Page.navigate", {"url": url})
        self._wait_event("Page.loadEventFired", start, self.timeout)
        res = self.evaluate(CHECK_JS)
        time.sleep(0.2)  # let late console / log events arrive
        with self._cv:
            evs = self.events[start:]
        res["errors"] = [e for e in (self._error_text(ev) for ev in evs) if e]
        return res

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", {"expression": expression, "awaitPromise": True, "returnByValue": True})
        if r.get("exceptionDetails"):
            raise RuntimeError(f"chromium: script failed: {r['exceptionDetails']}")
        return r["result"].get("value")

    @staticmethod
    def _error_text(ev: dict) -> str | None:
        m, p = ev.get("method"), ev.get("params", {})
        if m == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            return f"exception: {d.get('text')} {d.get('exception', {}).get('description', '')}".strip()
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            return "console.error: " + " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
        if m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            e = p["entry"]
            return f"log ({e.get('source')}): {e.get('text')} {e.get('url', '')}".strip()
        return None

    def screenshot(self, path: Path, max_height: int = 8000) -> Path:
        metrics = self.call("Page.getLayoutMetrics")
        size = metrics.get("cssContentSize") or metrics.get("contentSize")
        clip = {"x": 0, "y": 0, "width": max(1, int(size["width"])), "height": max(1, min(int(size["height"]), max_height)),
                "scale": 1}
        data = self.call("Page.captureScreenshot", {"format": "png", "clip": clip, "captureBeyondViewport": True})["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        try:
            self.call("Browser.close", session=None, timeout=5)
        except Exception:  # noqa: BLE001 - it may already be gone
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()
        for f in (self._w, self._r, self._log):
            try:
                f.close()
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
