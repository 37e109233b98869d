"""The live view of a running controller: a terminal table and a read-only web page.

Both read only the state directory's ``status.json`` (written about once a
second by the supervisor); neither can change anything in the run.

``watch_status(state_dir)`` redraws the status table in the terminal once a
second (rich); Ctrl-C ends it. ``serve_status(state_dir, host, port)`` serves
three paths and nothing else:

    /             the page (HTML, no front-end build step)
    /app.js       its script, which polls /status.json once a second
    /status.json  the status file, with its age and whether the run is alive

Only GET and HEAD are answered; every other method gets 405, every other
path 404, and no path reaches the file system beyond ``status.json``. The
server listens on 127.0.0.1 unless told otherwise (``[::1]:PORT`` for IPv6),
and bounds what a client can take (:class:`StatusServer`).
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from pathlib import Path

from .errors import BpcError
from .service.state import read_status
from .store import to_jsonable
from .service.status import judge, status_rows

__all__ = ["watch_status", "serve_status", "make_server", "parse_listen", "status_payload",
           "DEFAULT_LISTEN"]

DEFAULT_LISTEN = "127.0.0.1:8765"


def status_payload(state_dir) -> dict:
    """The status file as served: its fields plus ``age_s``, ``running``, ``why``.

    A missing or unreadable status is ``{"running": false, "why": ...}``.
    """
    try:
        st, age = read_status(state_dir)
    except BpcError as exc:
        return {"running": False, "why": str(exc), "age_s": None}
    running, why = judge(st, age)
    return dict(st, age_s=age, running=running, why=why)


# ----------------------------------------------------------------------------- terminal

def _render(state_dir):
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text
    try:
        st, age = read_status(state_dir)
    except BpcError as exc:
        return Text(f"{exc}\n(waiting; Ctrl-C to quit)", style="bold")
    running, why = judge(st, age)
    t = Table(title=f"bpc-rt status ({time.strftime('%H:%M:%S')}, Ctrl-C to quit)",
              show_header=False, expand=False)
    t.add_column("field", style="bold")
    t.add_column("value")
    for k, v in status_rows(st, age, state_dir):
        style = "bold red" if k in ("tripped",) or (k == "mode" and v == "tripped") else None
        t.add_row(k, v, style=style)
    parts = [t]
    att = st.get("attenuation_mics_db") or []
    if att:
        per = Table(title="attenuation per error mic (dB)", show_header=True)
        cols = min(10, len(att))
        for c in range(cols):
            per.add_column(f"+{c}", justify="right")
        for r in range(0, len(att), cols):
            cells = [f"{r + c + 1}: {'-' if att[r + c] is None else f'{att[r + c]:.1f}'}"
                     for c in range(min(cols, len(att) - r))]
            per.add_row(*cells)
        parts.append(per)
    if not running:
        parts.append(Text(why, style="bold red"))
    return Group(*parts)


def watch_status(state_dir, *, every_s: float = 1.0, once: bool = False) -> int:
    """Redraw the status table about every ``every_s`` seconds until Ctrl-C; return 0."""
    from rich.console import Console
    from rich.live import Live
    console = Console()
    if once:
        console.print(_render(state_dir))
        return 0
    try:
        with Live(_render(state_dir), console=console, auto_refresh=False,
                  screen=False) as live:
            while True:
                time.sleep(every_s)
                live.update(_render(state_dir), refresh=True)
    except KeyboardInterrupt:
        return 0


# ----------------------------------------------------------------------------- web page

_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>bpc-rt status</title>
<style>
 body { font: 14px system-ui, sans-serif; margin: 1.2em; color: #111; }
 h1 { font-size: 1.3em; margin: 0 0 .3em 0; }
 table { border-collapse: collapse; margin: .4em 0 1em 0; }
 td, th { padding: 2px 10px 2px 0; text-align: left; vertical-align: top; }
 th { font-weight: 600; }
 .num { font-variant-numeric: tabular-nums; text-align: right; }
 .bar { display: inline-block; height: 10px; background: #555; }
 .bad { color: #b00; font-weight: 700; }
 #state { font-weight: 700; }
 #main td { text-align: left; }
 small { color: #555; }
</style></head>
<body>
<h1>bpc-rt status <small>(read-only; refreshed every second)</small></h1>
<div>state: <span id="state">loading...</span> <span id="why" class="bad"></span></div>
<table id="main"><tbody>
 <tr><th>updated</th><td id="updated">-</td></tr>
 <tr><th>age</th><td id="age_s" class="num">-</td></tr>
 <tr><th>mode</th><td id="mode">-</td></tr>
 <tr><th>uptime</th><td id="uptime_s" class="num">-</td></tr>
 <tr><th>signal</th><td id="signal">-</td></tr>
 <tr><th>error mics (mean)</th><td id="mean_attenuation_mics_db" class="num">-</td></tr>
 <tr><th>worst mic</th><td id="worst" class="num">-</td></tr>
 <tr><th>output peak</th><td id="output_peak" class="num">-</td></tr>
 <tr><th>step</th><td id="step" class="num">-</td></tr>
 <tr><th>trips</th><td id="trips" class="num">-</td></tr>
 <tr><th>last trip</th><td id="last_trip">-</td></tr>
 <tr><th>xruns</th><td id="xruns" class="num">-</td></tr>
 <tr><th>callback</th><td id="callback">-</td></tr>
 <tr><th>checkpoint age</th><td id="checkpoint_age_s" class="num">-</td></tr>
</tbody></table>
<h2 style="font-size:1.1em">interior mics</h2>
<table><tbody id="interior"></tbody></table>
<div style="display:flex; gap:3em; align-items:flex-start">
<div><h2 style="font-size:1.1em">attenuation per error mic</h2>
<table><thead><tr><th>mic</th><th class="num">dB</th><th></th></tr></thead>
<tbody id="mics"></tbody></table></div>
<div><h2 style="font-size:1.1em">output peak per source</h2>
<table><thead><tr><th>source</th><th class="num">peak (FS)</th><th></th></tr></thead>
<tbody id="sources"></tbody></table></div></div>
<script src="/app.js"></script>
</body></html>
"""

_SCRIPT = r"""'use strict';
function fmt(v, d, unit) {
  if (v === null || v === undefined || Number.isNaN(v)) return '-';
  return Number(v).toFixed(d) + (unit || '');
}
function set(id, text) { document.getElementById(id).textContent = text; }
function row(cells) {
  const tr = document.createElement('tr');
  for (const [text, cls, width] of cells) {
    const td = document.createElement('td');
    if (cls) td.className = cls;
    if (width !== undefined) {
      const b = document.createElement('span');
      b.className = 'bar'; b.style.width = width + 'px'; td.appendChild(b);
    } else td.textContent = text;
    tr.appendChild(td);
  }
  return tr;
}
function show(s) {
  set('state', s.running ? 'running' : 'NOT RUNNING');
  set('why', s.running ? '' : (s.why || ''));
  document.body.dataset.updatedUnix = s.updated_unix === undefined ? '' : s.updated_unix;
  set('updated', s.updated || '-');
  set('age_s', fmt(s.age_s, 1, ' s'));
  set('mode', s.mode || '-');
  set('uptime_s', fmt(s.uptime_s, 0, ' s'));
  set('signal', s.signal || '-');
  set('mean_attenuation_mics_db', fmt(s.mean_attenuation_mics_db, 1, ' dB'));
  const att = s.attenuation_mics_db || [];
  let w = -1;
  att.forEach((a, i) => { if (a !== null && (w < 0 || a < att[w])) w = i; });
  set('worst', w < 0 ? '-' : 'mic ' + (w + 1) + ': ' + fmt(att[w], 1, ' dB'));
  set('output_peak', fmt(s.output_peak, 3));
  set('step', s.step === undefined || s.step === null ? '-' : String(s.step));
  set('trips', s.trips === undefined || s.trips === null ? '-' : String(s.trips));
  const lt = s.last_trip;
  set('last_trip', lt ? (typeof lt === 'string' ? lt :
      fmt(lt.t_s, 1, ' s') + ': ' + (lt.reason || '')) : '-');
  set('xruns', s.xruns === undefined || s.xruns === null ? '-' : String(s.xruns));
  const cb = s.callback_ms || {};
  set('callback', 'median ' + fmt(cb.median, 3) + ' ms, p99.9 ' + fmt(cb.p999, 3) +
      ' ms, max ' + fmt(cb.max, 3) + ' ms of ' + fmt(s.block_period_ms, 2) +
      ' ms; CPU p99.9 ' + fmt((cb.cpu || {}).p999, 3) + ' ms');
  set('checkpoint_age_s', fmt(s.checkpoint_unix != null ?
      Date.now() / 1000 - s.checkpoint_unix : s.checkpoint_age_s, 0, ' s'));
  const inter = document.getElementById('interior');
  inter.replaceChildren();
  for (const [name, a] of Object.entries(s.attenuation_interior_db || {}))
    inter.appendChild(row([[name], [fmt(a, 1, ' dB'), 'num']]));
  const mics = document.getElementById('mics');
  mics.replaceChildren();
  att.forEach((a, i) => {
    const tr = row([[String(i + 1)], [fmt(a, 1), 'num'],
                    ['', '', Math.max(0, Math.min(250, 5 * (a || 0)))]]);
    tr.id = 'mic-' + (i + 1);
    mics.appendChild(tr);
  });
  const srcs = document.getElementById('sources');
  srcs.replaceChildren();
  (s.output_peak_per_source || []).forEach((p, j) => {
    const tr = row([[String(j + 1)], [fmt(p, 3), 'num'],
                    ['', '', Math.max(0, Math.min(250, 250 * (p || 0)))]]);
    tr.id = 'source-' + (j + 1);
    srcs.appendChild(tr);
  });
}
async function poll() {
  try {
    const r = await fetch('/status.json', {cache: 'no-store'});
    show(await r.json());
  } catch (e) {
    set('state', 'NO CONNECTION'); set('why', String(e));
  }
}
poll();
setInterval(poll, 1000);
"""

_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; connect-src 'self'; "
                               "style-src 'unsafe-inline'; img-src 'none'; "
                               "frame-ancestors 'none'; form-action 'none'",
}


#: the request line and headers together (a browser's GET is well under 2 kB)
MAX_HEAD_BYTES = 16384
#: connections served at once; each one beyond gets 503 and is closed
MAX_CONNECTIONS = 256
#: a client has this long to send its request, and to take the answer, s
CLIENT_TIMEOUT_S = 5.0

_REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed",
            408: "Request Timeout", 431: "Request Header Fields Too Large",
            503: "Service Unavailable", 505: "HTTP Version Not Supported"}


def _response(code: int, body: bytes, ctype: str, *, head: bool = False,
              extra: dict | None = None) -> bytes:
    lines = [f"HTTP/1.1 {code} {_REASONS[code]}", "Server: bpc-rt-status",
             f"Content-Type: {ctype}", f"Content-Length: {len(body)}", "Connection: close"]
    lines += [f"{k}: {v}" for k, v in {**_HEADERS, **(extra or {})}.items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + (b"" if head else body)


def _text(code: int, msg: str, **kw) -> bytes:
    return _response(code, (msg + "\n").encode(), "text/plain; charset=utf-8", **kw)


class StatusServer:
    """The read-only status page: one asyncio loop, so that idle or slow clients cost a
    coroutine each, not a thread, and cannot starve the others.

    Bounded: the request head to :data:`MAX_HEAD_BYTES` (431 beyond), the time to
    send it and to take the answer to :data:`CLIENT_TIMEOUT_S` (then closed),
    :data:`MAX_CONNECTIONS` at once (503 beyond); one request per connection. Only
    HTTP/1.x GET and HEAD of three fixed paths are answered.

    ``serve_forever()`` runs the loop in the calling thread until ``shutdown()``
    (from another thread) or KeyboardInterrupt; ``server_address`` is bound at
    construction.
    """

    def __init__(self, state_dir, host: str = "127.0.0.1", port: int = 8765, *,
                 max_connections: int = MAX_CONNECTIONS, timeout_s: float = CLIENT_TIMEOUT_S):
        import socket
        self.state_dir = Path(state_dir)
        self.max_connections = int(max_connections)
        self.timeout_s = float(timeout_s)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            self.socket = socket.create_server((host, port), family=family, backlog=128)
        except OSError as exc:
            raise BpcError(f"--serve {host}:{port}: cannot listen: "
                           f"{exc.strerror or exc}") from None
        self.server_address = self.socket.getsockname()
        self.active = 0
        self._loop = None
        self._stop = None
        self._done = threading.Event()

    # -- life ----------------------------------------------------------------------
    def serve_forever(self, poll_interval: float | None = None) -> None:
        import asyncio
        self._done.clear()
        try:
            asyncio.run(self._main())
        finally:
            self._done.set()

    async def _main(self) -> None:
        import asyncio
        self._loop = asyncio.get_running_loop()
        self._loop.set_exception_handler(lambda loop, ctx: None)   # a client's hang-up
        self._stop = asyncio.Event()
        srv = await asyncio.start_server(self._client, sock=self.socket,
                                         limit=MAX_HEAD_BYTES)
        async with srv:
            await self._stop.wait()

    def shutdown(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._stop.set)
            self._done.wait(5.0)

    def server_close(self) -> None:
        with contextlib.suppress(OSError):
            self.socket.close()

    # -- one client ------------------------------------------------------------------
    async def _client(self, reader, writer) -> None:
        import asyncio
        self.active += 1
        try:
            if self.active > self.max_connections:
                answer = _text(503, "busy: too many connections", extra={"Retry-After": "1"})
            else:
                try:
                    head = await asyncio.wait_for(self._read_head(reader), self.timeout_s)
                except TimeoutError:
                    head = None
                    answer = _text(408, "request timed out")
                except (asyncio.LimitOverrunError, ValueError):
                    head = None
                    answer = _text(431, "request head too large")
                except (asyncio.IncompleteReadError, ConnectionError):
                    return                          # the client went away
                if head is not None:
                    answer = self._answer(head)
            writer.write(answer)
            await asyncio.wait_for(writer.drain(), self.timeout_s)
        except (OSError, TimeoutError, ConnectionError):
            pass                                    # a client that hangs up or stalls
        finally:
            self.active -= 1
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)

    @staticmethod
    async def _read_head(reader) -> bytes:
        """The request line and headers (up to the blank line), at most MAX_HEAD_BYTES."""
        got = b""
        while True:
            line = await reader.readuntil(b"\n")
            got += line
            if len(got) > MAX_HEAD_BYTES:
                raise ValueError("head too large")
            if line in (b"\r\n", b"\n"):
                return got
            if len(got) == len(line) and len(line.split()) < 3:
                return got                          # no version: answered with 400

    def _answer(self, head: bytes) -> bytes:
        words = head.split(b"\n", 1)[0].decode("latin-1").split()
        if len(words) != 3:
            return _text(400, "bad request: expected METHOD PATH HTTP/1.x")
        method, target, version = words
        if not version.startswith("HTTP/1."):
            return _text(505, "HTTP/1.0 and HTTP/1.1 only")
        if method not in ("GET", "HEAD"):
            return _text(405, "read-only: GET and HEAD only", extra={"Allow": "GET, HEAD"})
        h = method == "HEAD"
        path = target.split("?", 1)[0].split("#", 1)[0]
        if path in ("/", "/index.html"):
            return _response(200, _PAGE.encode(), "text/html; charset=utf-8", head=h)
        if path == "/app.js":
            return _response(200, _SCRIPT.encode(), "text/javascript; charset=utf-8", head=h)
        if path == "/status.json":
            body = json.dumps(to_jsonable(status_payload(self.state_dir)), default=str).encode()
            return _response(200, body, "application/json", head=h)
        return _text(404, "not found", head=h)


def parse_listen(text: str | None) -> tuple[str, int]:
    """``"PORT"``, ``"HOST:PORT"`` or None (127.0.0.1:8765) as (host, port)."""
    from .errors import ConfigError
    text = text or DEFAULT_LISTEN
    host, _, port = text.rpartition(":")
    host = (host or "127.0.0.1").strip("[]")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError([f"--serve: expected [HOST:]PORT, got {text!r}"]) from None
    if not 0 <= p <= 65535:
        raise ConfigError([f"--serve: port must be 0-65535, got {p}"])
    return host, p


def make_server(state_dir, host: str = "127.0.0.1", port: int = 8765) -> StatusServer:
    """A bound (not yet serving) read-only status server for ``state_dir``."""
    return StatusServer(state_dir, host, port)


def serve_status(state_dir, listen: str | None = None, *, log=print) -> int:
    """Serve the live page until Ctrl-C (or SIGTERM); return 0."""
    import signal
    host, port = parse_listen(listen)
    srv = make_server(state_dir, host, port)
    h, p = srv.server_address[:2]
    shown = f"[{h}]" if ":" in h else h
    log(f"serving http://{shown}:{p}/ read-only from {Path(state_dir) / 'status.json'} "
        f"(GET/HEAD only); Ctrl-C stops")
    if h not in ("127.0.0.1", "::1", "localhost"):
        log(f"WARNING: listening on {h}, beyond localhost: anyone who can reach it can read "
            f"the status")

    def _term(signum, frame):
        raise KeyboardInterrupt
    old = signal.signal(signal.SIGTERM, _term)
    try:
        srv.serve_forever(poll_interval=0.25)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        srv.server_close()
    return 0
