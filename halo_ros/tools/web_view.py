"""The live web page: its state model, its command gate and its HTTP server (stdlib, no ROS).

- :class:`History` keeps the plotted series (position and attitude errors, thrusts) over the
  last ``span`` s; :func:`page_state` is what ``GET /state`` carries (a JSON object, below);
- :class:`CommandGate` decides a button press: the command must be one of :data:`COMMANDS`
  (each the mission service it calls) and the request must carry the page's token in the
  ``X-Halo-Token`` header; else 404 / 403 with a one-line reason and no service is called;
- :class:`WebServer` serves ``/`` (the page, :data:`ASSETS`), ``/events`` (server-sent
  events: every new state, what the page listens to), ``/state`` (``?after=<seq>``: a long poll
  that answers when a state newer than ``seq`` exists) and
  ``POST /command/<name>`` from a thread (``http.server``); the caller provides the state
  bytes and the function that calls a service, so the server holds no robot logic.

``/state`` (world frame, m, rad; times s of the source's clock):
``seq`` (counts updates), ``t``, ``phase``, ``robot`` (``joints`` (n+1, 2) the ring's
top view, ``rotors`` (n, 2), ``thrust_fraction`` (n; null unknown) and ``rotor_colours`` (CSS),
``grippers`` (g, 3: x, y, state or -1) and ``gripper_colours``, ``cog`` (3), ``position`` (3,
base link), ``yaw``) or null, ``guard_radius``, ``target``
(``position``, ``yaw``) or null, ``object`` (k, 2) or null, ``grasp_form`` (n+1, 2) or null,
``path`` (k, 2), ``errors`` (``position`` m, ``attitude`` rad) or null, ``history`` (``t``,
``position_error``, ``attitude_error``, ``thrusts`` (k, n)), ``thrust_max`` N, ``health``
(``name``, ``level``, ``message``, ``stale``), ``commands``.

The server never reads a clock: whoever builds the state passes ``now``.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
import secrets
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import numpy as np

from halo_ros.core.interface_spec import SERVICES
from halo_ros.core.model import RobotModel
from halo_ros.core.rotation import quat_normalize, quat_to_matrix
from halo_ros.tools.live_view import (
    FrameData,
    Frames,
    LiveInputs,
    MarkerSpec,
    Trail,
    TransformSpec,
    VisualizerParams,
    json_number,
    scene,
    transforms,
)

#: Page button -> the mission service it calls.
COMMANDS: dict[str, str] = {c: f"mission/{c}" for c in ("start", "pause", "resume", "abort")}
assert all(s in SERVICES for s in COMMANDS.values()), "a page command names no service"
#: Header that carries the token.
TOKEN_HEADER = "X-Halo-Token"
#: The page's files (served from this folder).
ASSETS = Path(__file__).resolve().parent / "web"
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8"}
#: Host names a loopback-bound server answers to (a page reached by another name is refused:
#: a DNS-rebinding site cannot read or drive the robot through the user's browser).
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
#: Longest wait of a ``/state?after=`` request for a newer state, s.
LONG_POLL = 2.0
#: How often an event stream looks whether the server is closing, s.
EVENT_WAIT = 0.5
LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


def _r(a: Any, digits: int = 4) -> Any:
    """Nested lists of ``a`` rounded (JSON size); NaN/inf become None."""
    arr = np.asarray(a, dtype=float)
    out = np.round(arr, digits).tolist()
    if np.all(np.isfinite(arr)):
        return out
    return json.loads(json.dumps(out).replace("NaN", "null").replace("Infinity", "null"))


def css(rgba: tuple[float, float, float, float]) -> str:
    """``rgba(r, g, b, a)`` of an RGBA in [0, 1]."""
    r, g, b, a = rgba
    return f"rgba({round(255 * r)}, {round(255 * g)}, {round(255 * b)}, {a:g})"


class History:
    """The plotted series over the last ``span`` s (one sample per :meth:`add`), thrusts of
    ``n`` rotors. Each sample is encoded once, when added: :meth:`json` joins the texts."""

    COLUMNS = ("t", "position_error", "attitude_error", "thrusts")

    def __init__(self, span: float, n: int) -> None:
        self.span, self.n = float(span), int(n)
        self.times: deque[float] = deque()
        self.texts: dict[str, deque[str]] = {c: deque() for c in self.COLUMNS}

    def add(self, now: float, errors: tuple[float, float] | None,
            thrusts: np.ndarray | None) -> None:
        e_pos, e_att = errors if errors is not None else (math.nan, math.nan)
        thr = ([float(v) for v in thrusts] if thrusts is not None and len(thrusts) == self.n
               else [math.nan] * self.n)
        self.times.append(float(now))
        num = json_number
        texts = (num(now, 3), num(e_pos, 4), num(e_att, 4),
                 "[" + ",".join(num(v, 3) for v in thr) + "]")
        for col, text in zip(self.COLUMNS, texts, strict=True):
            self.texts[col].append(text)
        while self.times and self.times[0] < now - self.span:
            self.times.popleft()
            for d in self.texts.values():
                d.popleft()

    def json(self) -> str:
        """JSON text of the columns: ``t`` s, ``position_error`` m, ``attitude_error`` rad,
        ``thrusts`` (k, n) N (null where unknown)."""
        return "{" + ", ".join(f'"{c}": [' + ",".join(self.texts[c]) + "]"
                               for c in self.COLUMNS) + "}"

    def series(self) -> dict[str, Any]:
        """The columns as Python lists (:meth:`json` parsed)."""
        return json.loads(self.json())


def page_state(model: RobotModel, inputs: LiveInputs, history: History, now: float,
               seq: int, health_timeout: float, data: FrameData | None = None
               ) -> dict[str, Any]:
    """The ``/state`` object (module doc) of the inputs at ``now`` s (``data``: the frame's
    :class:`~halo_ros.tools.live_view.FrameData`, made here when not given)."""
    return json.loads(page_json(model, inputs, history, now, seq, health_timeout, data))


def page_json(model: RobotModel, inputs: LiveInputs, history: History, now: float,
              seq: int, health_timeout: float, data: FrameData | None = None) -> str:
    """:func:`page_state` as JSON text (the path and the history spliced in as the texts they
    keep)."""
    fields = _page_fields(model, inputs, now, seq, health_timeout,
                          data or FrameData(model, inputs))
    return (json.dumps(fields)[:-1] + ', "path": ' + inputs.trail.xy_json()
            + ', "history": ' + history.json() + "}")


def _page_fields(model: RobotModel, inputs: LiveInputs, now: float, seq: int,
                 health_timeout: float, d: FrameData) -> dict[str, Any]:
    """The ``/state`` object but its ``path`` and ``history``."""
    p = model.params
    robot = None
    if inputs.position is not None and inputs.quat is not None and d.kin is not None:
        R = quat_to_matrix(inputs.quat)
        kin = d.kin
        pos = inputs.position

        def world(pts2: np.ndarray) -> np.ndarray:
            return pos[:2] + pts2 @ R[:2, :2].T

        frac = d.fraction if d.fraction is not None else np.full(model.n, math.nan)
        gs = d.gripper_states
        colours = d.rotor_colours.tolist()
        robot = {"joints": _r(world(kin.joints)), "rotors": _r(world(kin.rotors)),
                 "thrust_fraction": _r(frac, 3),
                 "rotor_colours": [css(c) for c in colours],
                 "grippers": [[*g, s] for g, s in zip(_r(world(d.grippers)), gs, strict=True)],
                 "gripper_colours": [css(c) for c in d.gripper_colours.tolist()],
                 "cog": _r(pos + R @ d.cog),
                 "position": _r(pos), "yaw": round(math.atan2(R[1, 0], R[0, 0]), 4)}
    target = None
    if inputs.target is not None:
        tp, tq = inputs.target
        Rt = quat_to_matrix(quat_normalize(tq))
        target = {"position": _r(tp), "yaw": round(math.atan2(Rt[1, 0], Rt[0, 0]), 4)}
    errors = d.errors
    health = [{"name": name, "level": LEVELS.get(level, str(level)), "message": msg,
               "stale": bool(now - t > health_timeout)}
              for name, (level, msg, t) in sorted(inputs.health.items())]
    return {
        "seq": int(seq), "t": round(float(now), 3), "phase": inputs.phase, "robot": robot,
        "guard_radius": p.guard_radius, "target": target,
        "object": _r(inputs.outline[0]) if inputs.outline is not None else None,
        "grasp_form": _r(d.grasp_joints) if d.grasp_joints is not None else None,
        "errors": ({"position": round(errors[0], 4), "attitude": round(errors[1], 4)}
                   if errors is not None else None),
        "thrust_max": p.thrust_max, "health": health, "commands": list(COMMANDS),
    }


@dataclass(frozen=True)
class Decision:
    """What a command request gets: HTTP status, the one-line reason, the service to call
    (None: refused)."""

    status: int
    reason: str
    service: str | None = None


class CommandGate:
    """The token check and the command -> service mapping (module doc). ``token`` '' draws a
    random one (:attr:`token`)."""

    def __init__(self, token: str = "") -> None:
        self.token = token or secrets.token_urlsafe(18)

    def decide(self, command: str, presented: str | None) -> Decision:
        """Whether ``command`` with token ``presented`` (None: none sent) may run."""
        service = COMMANDS.get(command)
        if service is None:
            return Decision(HTTPStatus.NOT_FOUND,
                            f"unknown command {command!r} (known: {', '.join(COMMANDS)})")
        if not presented:
            return Decision(HTTPStatus.FORBIDDEN, "read-only: no token given (the visualizer "
                                                  "logs it at start-up)")
        if not hmac.compare_digest(presented.encode(), self.token.encode()):
            return Decision(HTTPStatus.FORBIDDEN, "wrong token: the page stays read-only")
        return Decision(HTTPStatus.OK, f"calling {service}", service)


def host_allowed(host_header: str | None, bound: str) -> bool:
    """Whether a request's ``Host`` header may reach a server bound to ``bound``: any name when
    bound beyond loopback, only a loopback name when bound to loopback."""
    if not _loopback(bound):
        return True
    if not host_header:
        return False
    h = host_header.strip()
    name = h[1:h.index("]")] if h.startswith("[") and "]" in h else h.rsplit(":", 1)[0]
    return _loopback(name)


def _loopback(name: str) -> bool:
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


class LiveView:
    """The visualizer's state: the inputs (written under :attr:`lock`), the plotted history and
    the latest ``/state`` body; :meth:`tick` makes one frame (markers, transforms, state).

    The ``/state`` body is built at the tick only when one was asked for since the previous
    tick (an open page asks for each); otherwise the first request builds it, from the inputs
    as they are then, with the last tick's ``seq`` and time."""

    def __init__(self, model: RobotModel, params: VisualizerParams,
                 frames: Frames | None = None) -> None:
        self.model, self.params = model, params
        self.frames = frames or Frames()
        self.inputs = LiveInputs(Trail(params.trail_length, params.trail_step))
        self.history = History(params.history, model.n)
        self.lock = threading.Lock()
        self._fresh = threading.Condition()
        self.seq = 0
        self.errors: tuple[float, float] | None = None  # at the last tick: m, rad
        self._state_seq, self._state_t = 0, 0.0  # of the latest state: seq, time s
        self._state: bytes | None = None  # its body, None until asked for
        self._asked = False  # a state was asked for since the last tick
        self._memo: dict = {}  # FrameData's forms kept from tick to tick

    def _page_json(self, now: float, seq: int, data: FrameData | None = None) -> bytes:
        return page_json(self.model, self.inputs, self.history, now, seq,
                         self.params.health_timeout, data).encode()

    def tick(self, now: float) -> tuple[list[MarkerSpec], list[TransformSpec]]:
        """One frame at ``now`` s: the markers and transforms, and the next ``/state`` (its
        body built here when one was asked for since the last tick)."""
        with self._fresh:
            wanted, self._asked = self._asked, False
        with self.lock:
            inp = self.inputs
            data = FrameData(self.model, inp, self._memo)
            markers = scene(self.model, inp, self.frames, self.params.arrow_scale, data)
            tfs = transforms(self.model, inp.position, inp.quat, inp.q, self.frames, data.kin)
            self.errors = data.errors
            self.history.add(now, self.errors, inp.thrusts)
            self.seq += 1
            seq = self.seq
            body = self._page_json(now, seq, data) if wanted else None
        with self._fresh:
            self._state, self._state_seq, self._state_t = body, seq, now
            self._fresh.notify_all()
        return markers, tfs

    def state(self) -> bytes:
        """The latest ``/state`` body (JSON)."""
        return self.stamped_state()[1]

    def stamped_state(self) -> tuple[int, bytes]:
        """(its ``seq``, the latest ``/state`` body); the next tick builds its body too."""
        with self._fresh:
            if self._state is None:
                with self.lock:
                    self._state = self._page_json(self._state_t, self._state_seq)
            self._asked = True
            return self._state_seq, self._state

    def wait_newer(self, seq: int, timeout: float) -> None:
        """Block until a state newer than ``seq`` exists or ``timeout`` s have passed (the
        page's long poll: one answer per new state, none in between)."""
        with self._fresh:
            self._fresh.wait_for(lambda: self._state_seq > seq, timeout)


#: ``call(service) -> (success, message)``: runs a mission service (the node's client).
ServiceCall = Callable[[str], tuple[bool, str]]


class WebServer:
    """The page's HTTP server on ``host``:``port`` (0 = a free port) in a daemon thread.

    ``state()`` returns the latest ``/state`` body (JSON bytes); with ``view`` (whose
    :meth:`LiveView.state` that is), ``/state?after=<seq>`` waits for a newer state and
    ``/events`` sends each one (without: at once / the current one); ``call`` runs a service for
    an allowed command (an exception or a timeout in it is answered 503 with its message)."""

    def __init__(self, host: str, port: int, state: Callable[[], bytes], gate: CommandGate,
                 call: ServiceCall, view: LiveView | None = None) -> None:
        self.gate, self.state, self.call, self.host = gate, state, call, host
        self.view = view
        self.closing = False
        self.ticker = threading.Event()  # set at close: ends event streams without ``wait``
        handler = type("Handler", (_Handler,), {"server_ref": self})
        self.httpd = ThreadingHTTPServer((host, port), handler)
        self.httpd.daemon_threads = True
        self.port = int(self.httpd.server_address[1])
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="web_view",
                                       daemon=True)
        self.requests = 0

    @property
    def url(self) -> str:
        """The page's address (no token)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> WebServer:
        self.thread.start()
        return self

    def close(self) -> None:
        """Stop serving and release the port (event streams end within EVENT_WAIT s)."""
        self.closing = True
        self.ticker.set()
        if self.thread.is_alive():
            self.httpd.shutdown()
        self.httpd.server_close()


class _Handler(BaseHTTPRequestHandler):
    server_ref: WebServer
    server_version = "halo_web/1"
    protocol_version = "HTTP/1.1"  # keep-alive: the page's polls reuse one connection

    def log_message(self, format: str, *args: Any) -> None:
        pass  # no per-request lines on the node's output

    def _send(self, status: int, body: bytes, ctype: str = "application/json") -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, obj: dict[str, Any]) -> None:
        self._send(status, json.dumps(obj).encode())

    def _host_ok(self) -> bool:
        srv = self.server_ref
        srv.requests += 1
        if host_allowed(self.headers.get("Host"), srv.host):
            return True
        self._json(HTTPStatus.FORBIDDEN, {"ok": False, "message": "host not allowed: open the "
                                          "page as localhost / 127.0.0.1"})
        return False

    def do_GET(self) -> None:
        if not self._host_ok():
            return
        path, _, query = self.path.partition("?")
        if path == "/events":
            self._events()
            return
        if path == "/state":
            srv = self.server_ref
            after = parse_qs(query).get("after", [""])[0]
            if srv.view is not None and after.lstrip("-").isdigit():
                srv.view.wait_newer(int(after), LONG_POLL)
            self._send(HTTPStatus.OK, srv.state())
            return
        name = "index.html" if path == "/" else path.lstrip("/")
        f = ASSETS / name
        if "/" in name or f.suffix not in _CONTENT_TYPES or not f.is_file():
            self._json(HTTPStatus.NOT_FOUND, {"ok": False, "message": f"no {path}"})
            return
        self._send(HTTPStatus.OK, f.read_bytes(), _CONTENT_TYPES[f.suffix])

    def _events(self) -> None:
        """Server-sent events: each new state as one ``data:`` line, until the client goes or
        the server closes (the page's live feed: no round trip per state)."""
        srv = self.server_ref
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        sent = None
        try:
            self.wfile.write(b"retry: 1000\n\n")
            while not srv.closing:
                seq, body = srv.view.stamped_state() if srv.view is not None else (0, srv.state())
                if body is not sent:
                    self.wfile.write(b"data: " + body + b"\n\n")
                    self.wfile.flush()
                    sent = body
                if srv.view is not None:
                    srv.view.wait_newer(seq, EVENT_WAIT)
                elif srv.ticker.wait(EVENT_WAIT):
                    return
        except OSError:
            return  # the page went away

    def do_POST(self) -> None:
        if not self._host_ok():
            return
        n = int(self.headers.get("Content-Length") or 0)
        if n:
            self.rfile.read(min(n, 1 << 16))
        path = self.path.split("?", 1)[0]
        if not path.startswith("/command/"):
            self._json(HTTPStatus.NOT_FOUND, {"ok": False, "message": f"no {path}"})
            return
        srv = self.server_ref
        d = srv.gate.decide(path[len("/command/"):], self.headers.get(TOKEN_HEADER))
        if d.service is None:
            self._json(d.status, {"ok": False, "message": d.reason})
            return
        try:
            ok, msg = srv.call(d.service)
        except Exception as exc:  # noqa: BLE001 - the page gets the reason, the server lives
            self._json(HTTPStatus.SERVICE_UNAVAILABLE,
                       {"ok": False, "message": f"{d.service}: {exc}"})
            return
        self._json(HTTPStatus.OK, {"ok": bool(ok), "message": f"{d.service}: {msg}"})
