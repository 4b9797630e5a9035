"""The console's web server (aiohttp): the page, a WebSocket push, guarded commands.

Never in the control path. :meth:`ConsoleServer.offer` (a snapshot, 4 Hz in ``swarmctl
fly``) and :meth:`ConsoleServer.offer_motion` (the vehicles' positions and velocities
between snapshots) are synchronous and O(1): together they keep at most one frame per
``1 / rate_hz`` of flight time, and only the newest waits (a newer offer replaces it).
A push task turns a snapshot into its message (:mod:`swarmctl.console.protocol`) and
its JSON once (a motion frame is a few kilobytes of binary, built in microseconds),
and hands it to each page's own bounded queue, which drops its oldest message when
that page reads slowly (counted in :attr:`ConsoleServer.stats`); no page can hold up
another, the push task, or the flight. Without a page open, nothing is built at all.

Commands (``POST /api/command``) carry the token in ``Authorization: Bearer <token>``;
the body is an MQTT command's payload, parsed by the same code
(:func:`swarmctl.telemetry.commands.parse_command`, sender ``web``), and an accepted
command joins :attr:`ConsoleServer.commands`, which the flight drains with MQTT's.
Without the token the page is read-only. The WebSocket refuses pages of another
origin (a page elsewhere cannot read the telemetry through the operator's browser).
Protocol: docs/console.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import os
import socket
import ssl
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from swarmctl.console.protocol import (
    event_message,
    motion_frame,
    snapshot_head,
    snapshot_message,
    vehicle_json,
)
from swarmctl.errors import UserError
from swarmctl.rate import RateSchedule
from swarmctl.state import SwarmSnapshot
from swarmctl.telemetry.commands import (
    MAX_JSON_DEPTH,
    MAX_PAYLOAD_BYTES,
    CommandError,
    OperatorCommand,
    check_json_depth,
    parse_command,
)
from swarmctl.telemetry.jsonsafe import dumps
from swarmctl.urls import is_loopback_host

__all__ = ["ConsoleServer", "ConsoleStats", "parse_bind", "tls_context"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).with_name("static")
DEFAULT_PORT = 8765
_EVENTS_KEPT = 500        # the event log a page gets when it connects
_MAX_PAGES = 32           # WebSocket clients at once; more are refused (503)
_MAX_BODY_BYTES = 16384   # a command body; parse_command then applies its own 4 KiB bound
_YIELD_EVERY = 32         # vehicles converted between event-loop yields in the push task


@dataclass
class ConsoleStats:
    offered: int = 0      # snapshots handed to offer()
    accepted: int = 0     # kept by the rate limit
    replaced: int = 0     # accepted, then replaced by a newer one before the push task took it
    pushed: int = 0       # snapshot messages built and handed to the pages
    motion_pushed: int = 0  # motion frames (the positions between snapshots) handed to the pages
    dropped: int = 0      # messages a slow page never got (its queue full: drop-oldest)
    pages: int = 0        # WebSocket pages connected now
    refused_pages: int = 0
    commands: int = 0     # accepted commands
    refused: int = 0      # refused commands (any reason)


def parse_bind(text: str, *, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``"[HOST:]PORT"`` (``[::1]:PORT`` for IPv6) as (host, port); UserError naming the value."""
    raw = text.strip()
    host, sep, port_text = raw.rpartition(":")
    if not sep:
        host, port_text = default_host, raw
    host = host.strip("[]") or default_host
    try:
        port = int(port_text)
    except ValueError:
        raise UserError(f"--web {raw!r}: expected [HOST:]PORT, e.g. 8765 or 127.0.0.1:8765") from None
    if not 0 <= port <= 65535:
        raise UserError(f"--web {raw!r}: port {port} is out of range 0-65535")
    return host, port


def tls_context(cert: str | None, key: str | None) -> ssl.SSLContext | None:
    """A server TLS context from a certificate and key (PEM); None for neither."""
    if cert is None and key is None:
        return None
    if cert is None:
        raise UserError("--web-key needs --web-cert")
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        ctx.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as err:
        raise UserError(f"--web-cert {cert}: cannot load the certificate and key: "
                        f"{getattr(err, 'strerror', None) or err}") from None
    return ctx



class _Page:
    """One open page: its WebSocket, the newest snapshot not yet sent, and its events."""

    def __init__(self, ws: web.WebSocketResponse, stats: ConsoleStats) -> None:
        self.ws = ws
        self.stats = stats
        self.snapshot: str | None = None  # only the newest waits: an older one is dropped
        self.motion: bytes | None = None  # the newest motion frame after that snapshot
        self.events: deque[str] = deque()
        self.ready = asyncio.Event()

    def put_snapshot(self, text: str) -> None:
        if self.snapshot is not None:
            self.stats.dropped += 1
        self.snapshot = text
        self.motion = None  # older than the snapshot, which has every position too
        self.ready.set()

    def put_motion(self, frame: bytes) -> None:
        if self.motion is not None:
            self.stats.dropped += 1
        self.motion = frame
        self.ready.set()

    def put_event(self, text: str) -> None:
        if len(self.events) >= _EVENTS_KEPT:
            self.events.popleft()
            self.stats.dropped += 1
        self.events.append(text)
        self.ready.set()

    async def write(self) -> None:
        while not self.ws.closed:
            self.ready.clear()
            while self.events:
                await self.ws.send_str(self.events.popleft())
            if self.snapshot is not None:
                text, self.snapshot = self.snapshot, None
                await self.ws.send_str(text)
            elif self.motion is not None:
                frame, self.motion = self.motion, None
                await self.ws.send_bytes(frame)
            if not self.events and self.snapshot is None and self.motion is None:
                await self.ready.wait()


class ConsoleServer:
    """``url = await server.start()`` ... ``server.offer(snapshot)`` ... ``await server.close()``.

    ``hello`` is the first message every page gets (``protocol.hello_message`` for a
    flight, ``replay.load_replay(...).hello`` for a replay). ``token`` None: read-only
    (commands refused as disabled). ``replay``: the ``/api/replay`` body; a replay
    console takes no commands and no snapshots.
    """

    def __init__(
        self,
        hello: dict[str, Any],
        *,
        replay: dict[str, Any] | None = None,
        token: str | None = None,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        vehicle_ids: Sequence[str] = (),
        rate_hz: float = 10.0,
        ssl_context: ssl.SSLContext | None = None,
        extras: Callable[[], dict[str, Any]] | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.hello = hello
        self.replay = replay
        self.token = token
        self.host = host
        self.port = port
        self.vehicle_ids = tuple(vehicle_ids) or tuple(hello.get("vehicle_ids", ()))
        self.ssl_context = ssl_context
        self.stats = ConsoleStats()
        self.commands: asyncio.Queue[OperatorCommand] = asyncio.Queue(maxsize=64)
        self.events: deque[dict[str, Any]] = deque(maxlen=_EVENTS_KEPT)
        self.last_snapshot_json: str | None = None  # the newest pushed snapshot message
        self._last_time_s: float | None = None
        self._extras = extras
        self._clock = clock
        self._latest: SwarmSnapshot | None = None
        self._schedule = RateSchedule(1.0 / rate_hz)  # snapshots and motion frames together
        self._full_owed = False  # a snapshot came too early for the schedule: the next frame is one
        self._pending: tuple[SwarmSnapshot, dict[str, Any]] | bytes | None = None
        self._wakeup = asyncio.Event()
        self._pages: set[_Page] = set()
        self._hello_text = dumps(hello)
        self._replay_text = None if replay is None else dumps(replay)
        self._runner: web.AppRunner | None = None
        self._push_task: asyncio.Task[None] | None = None
        self.url = ""

    # --- the flight's side: never blocks ------------------------------------------------------
    def offer(self, snapshot: SwarmSnapshot) -> bool:
        """Keep ``snapshot`` for the pages if a frame is due; True if it was kept."""
        self.stats.offered += 1
        self._latest = snapshot  # for GET /api/state
        if not self._pages:
            return False  # nobody is looking: nothing to build
        if not self._schedule.keep(snapshot.time_s):
            self._full_owed = True  # the next frame due sends this one (the table's figures)
            return False
        self._keep_full(snapshot)
        return True

    def offer_motion(self, time_s: float, position_ned_m: Any, velocity_ned_m_s: Any) -> bool:
        """Keep a motion frame (positions and velocities, ``hello.vehicle_ids`` order) if a frame
        is due; True if kept. A snapshot the schedule refused goes instead."""
        if not self._pages or isinstance(self._pending, tuple):
            return False  # nobody looking, or a snapshot not yet taken (it has the positions)
        if not self._schedule.keep(time_s):
            return False
        if self._full_owed and self._latest is not None:
            self._keep_full(self._latest)
        else:
            self._keep(motion_frame(time_s, position_ned_m, velocity_ned_m_s))
        return True

    def _keep_full(self, snapshot: SwarmSnapshot) -> None:
        self._full_owed = False
        self._keep((snapshot, self._extras() if self._extras is not None else {}))

    def _keep(self, frame: tuple[SwarmSnapshot, dict[str, Any]] | bytes) -> None:
        """``frame`` waits for the push task, in place of any frame still waiting."""
        self.stats.accepted += 1
        if self._pending is not None:
            self.stats.replaced += 1
        self._pending = frame
        self._wakeup.set()

    def event(self, time_s: float, text: str, level: str = "info") -> None:
        """An event-log line for every page (and for pages that open later)."""
        msg = event_message(time_s, text, level)
        self.events.append(msg)
        if self._pages:
            body = dumps(msg)
            for page in self._pages:
                page.put_event(body)

    @property
    def url_with_token(self) -> str:
        return f"{self.url}?token={self.token}" if self.token else self.url

    # --- lifetime ---------------------------------------------------------------------------------
    async def start(self) -> str:
        app = web.Application(client_max_size=_MAX_BODY_BYTES)
        app.router.add_get("/", self._index)
        app.router.add_get("/api/hello", self._get_hello)
        app.router.add_get("/api/state", self._get_state)
        app.router.add_get("/api/replay", self._get_replay)
        app.router.add_post("/api/command", self._post_command)
        app.router.add_get("/ws", self._websocket)
        app.router.add_static("/static/", STATIC_DIR, show_index=False, follow_symlinks=False)
        app.on_response_prepare.append(_security_headers)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        try:
            family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
            sock = socket.create_server((self.host, self.port), family=family)
        except OSError as err:
            await runner.cleanup()
            why = os.strerror(err.errno) if err.errno else str(err)
            raise UserError(f"--web {self.host}:{self.port}: cannot listen: {why}") from None
        self.port = int(sock.getsockname()[1])  # the port the system chose for port 0
        await web.SockSite(runner, sock, ssl_context=self.ssl_context).start()
        self._runner = runner
        scheme = "https" if self.ssl_context is not None else "http"
        shown = f"[{self.host}]" if ":" in self.host else self.host
        self.url = f"{scheme}://{shown}:{self.port}/"
        if self.replay is None:
            self._push_task = asyncio.create_task(self._push(), name="console-push")
        return self.url

    async def close(self) -> None:
        task, self._push_task = self._push_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for page in list(self._pages):
            with contextlib.suppress(Exception):
                await page.ws.close()
        runner, self._runner = self._runner, None
        if runner is not None:
            await runner.cleanup()

    async def __aenter__(self) -> ConsoleServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # --- push -------------------------------------------------------------------------------------
    async def _push(self) -> None:
        while True:
            await self._wakeup.wait()
            self._wakeup.clear()
            pending, self._pending = self._pending, None
            if pending is None or not self._pages:
                continue
            if isinstance(pending, bytes):
                self.stats.motion_pushed += 1
                for page in list(self._pages):
                    page.put_motion(pending)
                continue
            snap, extras = pending
            body = await self._encode(snap, extras)
            self.last_snapshot_json, self._last_time_s = body, snap.time_s
            self.stats.pushed += 1
            for page in list(self._pages):
                page.put_snapshot(body)

    async def _encode(self, snap: SwarmSnapshot, extras: dict[str, Any]) -> str:
        """The message's JSON, in pieces of ``_YIELD_EVERY`` vehicles with the event loop free
        between them (at 250 vehicles about 1 ms in all: protocol.vehicle_json)."""
        await asyncio.sleep(0)  # let a control tick due now run first
        head = dumps(snapshot_head(snap, target_ne_m=extras.get("target_ne_m"),
                                   sensed_points_ne_m=extras.get("sensed_points_ne_m")))
        pieces: list[str] = []
        vehicles = snap.vehicles
        for k in range(0, len(vehicles), _YIELD_EVERY):
            pieces.append(",".join([vehicle_json(v) for v in vehicles[k:k + _YIELD_EVERY]]))
            await asyncio.sleep(0)
        return f'{head[:-1]},"vehicles":[{",".join(p for p in pieces if p)}]}}'

    # --- handlers ---------------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        response = web.FileResponse(STATIC_DIR / "index.html")
        response.headers["Content-Security-Policy"] = content_security_policy(
            self.hello.get("tile_url"))
        return response

    async def _get_hello(self, request: web.Request) -> web.Response:
        return web.Response(text=self._hello_text, content_type="application/json")

    async def _get_state(self, request: web.Request) -> web.Response:
        snapshot = self.last_snapshot_json or "null"
        latest = self._latest
        if latest is not None and (self._last_time_s is None or latest.time_s > self._last_time_s):
            snapshot = dumps(snapshot_message(latest))  # no page open: built on demand
        rest = dumps({"events": list(self.events),
                      "stats": {"pages": self.stats.pages, "pushed": self.stats.pushed,
                                "dropped": self.stats.dropped}})
        text = f'{{"hello":{self._hello_text},"snapshot":{snapshot},{rest[1:]}'
        return web.Response(text=text, content_type="application/json")

    async def _get_replay(self, request: web.Request) -> web.Response:
        if self._replay_text is None:
            return _json({"ok": False, "error": "this console is live, not a replay"}, 404)
        return web.Response(text=self._replay_text, content_type="application/json")

    async def _post_command(self, request: web.Request) -> web.Response:
        try:
            command = await self._accept(request)
            self.commands.put_nowait(command)
        except CommandError as err:
            self.stats.refused += 1
            status = {"unauthorised": 401, "disabled": 403, "queue_full": 503}.get(err.code, 400)
            log.warning("console command refused (%s): %s", err.code, err.reason)
            self.event(self._now(), f"command refused ({err.code}): {err.reason}", "command")
            return _json({"ok": False, "code": err.code, "error": err.reason, "id": err.request_id},
                         status)
        except asyncio.QueueFull:
            self.stats.refused += 1
            return _json({"ok": False, "code": "queue_full", "error": "command queue full; try again",
                          "id": None}, 503)
        self.stats.commands += 1
        who = command.vehicle_id or "all"
        log.info("console command %s for %s", command.action, who)
        self.event(self._now(), f"command {command.action} for {who} accepted", "command")
        return _json({"ok": True, "ack": command.to_dict()}, 200)

    async def _accept(self, request: web.Request) -> OperatorCommand:
        if self.replay is not None:
            raise CommandError("a replay takes no commands", code="disabled")
        if self.token is None:
            raise CommandError("this console is read-only (started without a token)", code="disabled")
        given = request.headers.get("Authorization", "")
        scheme, _, value = given.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(),
                                                                  self.token.encode()):
            raise CommandError("a command needs the token swarmctl printed at start "
                               "(Authorization: Bearer <token>)", code="unauthorised")
        try:
            raw = await request.read()
        except web.HTTPRequestEntityTooLarge:
            raise CommandError(f"body larger than {_MAX_BODY_BYTES} bytes", code="too_large") from None
        if len(raw) > MAX_PAYLOAD_BYTES:
            raise CommandError(f"body of {len(raw)} bytes exceeds {MAX_PAYLOAD_BYTES}", code="too_large")
        action = _action_of(raw)
        return parse_command(raw, self.vehicle_ids, action=action, sender="web")

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if not _same_origin(request):
            return _json({"ok": False, "error": "another origin may not read this console"}, 403)
        if len(self._pages) >= _MAX_PAGES:
            self.stats.refused_pages += 1
            return _json({"ok": False, "error": f"at most {_MAX_PAGES} pages at once"}, 503)
        # permessage-deflate only off this machine: on loopback a 250-vehicle snapshot (~110 kB,
        # ~11 kB deflated) costs nothing to send and ~1.2 ms of deflate per page and message
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096,
                                   compress=not is_loopback_host(self.host))
        await ws.prepare(request)
        # what a page needs first, sent whole (its handler may wait: nothing else does)
        await ws.send_str(self._hello_text)
        for e in list(self.events):
            await ws.send_str(dumps(e))
        if self.last_snapshot_json is not None:
            await ws.send_str(self.last_snapshot_json)
        page = _Page(ws, self.stats)
        self._pages.add(page)
        self.stats.pages = len(self._pages)
        writer = asyncio.create_task(page.write(), name="console-page")
        try:
            async for msg in ws:  # the page sends nothing; read to see it close
                if msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                    break
        finally:
            self._pages.discard(page)
            self.stats.pages = len(self._pages)
            writer.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError, RuntimeError):
                await writer
        return ws

    def _now(self) -> float:
        if self._clock is not None:
            return self._clock()
        return self._last_time_s if self._last_time_s is not None else 0.0


def _action_of(raw: bytes) -> str:
    """The action a web command names in its body (MQTT takes it from the topic)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise CommandError("body is not UTF-8 text") from None
    check_json_depth(text, MAX_JSON_DEPTH)
    try:
        data = json.loads(text)
    except (ValueError, RecursionError):
        raise CommandError("body is not a JSON object") from None
    if not isinstance(data, dict) or not isinstance(data.get("action"), str):
        raise CommandError('body: expected {"action": "land|hold|resume|rtl", "vehicle": ...}')
    return str(data["action"]).lower()


def _same_origin(request: web.Request) -> bool:
    origin = request.headers.get("Origin")
    if origin is None:
        return True  # not a browser page (a script, a test client)
    return urlsplit(origin).netloc == request.host


def content_security_policy(tile_url: str | None) -> str:
    """The page's policy: its own modules and server only, images also from the tile host."""
    images = "'self' data:"
    if tile_url:
        parts = urlsplit(tile_url)
        if parts.scheme in ("http", "https") and parts.netloc:
            images += f" {parts.scheme}://{parts.netloc}"
    return ("default-src 'self'; script-src 'self'; style-src 'self'; "
            f"img-src {images}; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'")


async def _security_headers(request: web.Request, response: web.StreamResponse) -> None:
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "no-referrer"  # the token in the URL stays here
    response.headers["Cache-Control"] = "no-store"


def _json(body: dict[str, Any], status: int) -> web.Response:
    return web.Response(text=dumps(body), status=status, content_type="application/json")
