"""A headless Chromium (Debian's ``chromium`` package) driven over the DevTools protocol, for the
tests of the pages the project serves: open a page, evaluate JavaScript in it, take a screenshot."""
from __future__ import annotations

import base64
import contextlib
import json
import re
import shutil
import subprocess
import tempfile
import time
import urllib.request


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Chromium:
    def __init__(self, width: int = 1400, height: int = 950, timeout_s: float = 30.0):
        exe = chromium_path()
        if exe is None:
            raise FileNotFoundError("no chromium on PATH (Debian: apt-get install chromium)")
        self.profile = tempfile.mkdtemp(prefix="hil-chromium-")
        self.p = subprocess.Popen([exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                                   "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
                                   f"--window-size={width},{height}", "about:blank"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        end = time.monotonic() + timeout_s
        self.port = None
        while time.monotonic() < end:
            line = self.p.stderr.readline()
            if not line and self.p.poll() is not None:
                break
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            if m:
                self.port = int(m.group(1))
                break
        if self.port is None:
            self.close()
            raise RuntimeError("chromium did not start its DevTools endpoint")
        self.ws = None
        self._id = 0
        self._stack = contextlib.ExitStack()

    def open(self, url: str) -> None:
        from websockets.sync.client import connect
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}/json/new?{url}", method="PUT")
        page = json.loads(urllib.request.urlopen(req, timeout=10).read())
        self.ws = self._stack.enter_context(connect(page["webSocketDebuggerUrl"], max_size=64 << 20, open_timeout=10))

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            r = json.loads(self.ws.recv(timeout=20))
            if r.get("id") == self._id:
                if "error" in r:
                    raise RuntimeError(f"{method}: {r['error']}")
                return r["result"]

    def eval(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expr: str, timeout_s: float = 15.0, every_s: float = 0.1):
        end = time.monotonic() + timeout_s
        expr = f"(typeof scope !== 'undefined') && ({expr})"      # (the page may still be loading)
        while time.monotonic() < end:
            v = self.eval(expr)
            if v:
                return v
            time.sleep(every_s)
        raise TimeoutError(f"{expr} still false after {timeout_s} s")

    def screenshot(self, path) -> None:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        with open(path, "wb") as fh:
            fh.write(base64.b64decode(data))

    def close(self) -> None:
        try:
            self._stack.close()
        finally:
            if self.p.poll() is None:
                self.p.kill()
                self.p.wait(5)
            shutil.rmtree(self.profile, ignore_errors=True)
