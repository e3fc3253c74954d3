"""The flight analysis's figures beyond Fig. 12/13 and the phase-label band (matplotlib, no rclpy).

Each ``*_figure`` function builds one matplotlib Figure from a
:class:`~halo_ros.tools.analysis.FlightData` (None when the bag lacks what it needs);
:func:`write_figures` saves them as PNGs beside ``flight.png``:

- ``top_view.png``: the CoG path in ``world`` (x, y), the ring's outline (links joint to joint,
  guard circles) at the end of every key-form phase (``transform: …``), the object's outline
  (``form_optimizer/object``, else ``simulator/object``) and the grippers' points at the grasp
  (the first ``simulator/grasped`` true, else the start of the ``grasp`` phase);
- ``form_metrics.png``: ring closure error (mm) and the smallest guard-circle gap (cm, 0 =
  touching) over time;
- ``payload.png``: the flight controller's payload estimate (kg, |force| / g of
  ``flight_controller/payload_estimate``) against the simulator's truth (the object's mass while
  ``simulator/grasped`` is true, 0 otherwise; while it is set down, still grasped, its weight
  leaves the ring before the release, and the estimate follows);
- ``thrust_fraction.png``: each rotor's command as a fraction of ``thrust_max``;
- ``compare.png`` (``halo_analyze --compare A B``): two flights overlaid, |CoG error| and yaw
  error over the time since each one's first phase mark.

Phase names sit in a band above the first panel (:func:`phase_band`): each label goes to the
lowest row where its box (measured with the renderer) clears the labels already in that row.

The figures are matplotlib ``Figure`` objects on the Agg canvas (no pyplot, imported on the first
figure), laid out with fixed margins in inches (:func:`layout`: no measuring pass) and drawn once
by :func:`save` at :data:`DPI`. A series longer
than :data:`MAX_POINTS` is drawn from its envelope (:func:`envelope`: the first and last sample
and each bucket's minimum and maximum, samples of the series), which looks the same at the
figure's width in pixels.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from halo_ros.core.model import RobotModel

if TYPE_CHECKING:
    from halo_ros.tools.analysis import ErrorSeries, FlightData, Phase

PAYLOAD_TOPIC = "flight_controller/payload_estimate"
OBJECT_TOPIC = "form_optimizer/object"
#: Topics these figures read besides the analysed ones (the simulator's when a bag has them).
EXTRA_TOPICS = (PAYLOAD_TOPIC, OBJECT_TOPIC, "simulator/grasped", "simulator/object")
#: Gap between two labels of one row of the phase band, pixels.
LABEL_PAD = 4.0
LABEL_SIZE = 7
#: Resolution of the written PNGs, dots per inch.
DPI = 110
#: zlib level of the written PNGs (1: the fastest; the pixels are the same at any level, the
#: files about the size of PIL's default-level RGBA ones).
PNG_COMPRESS_LEVEL = 1
#: Figure margins, inches: left (y tick labels and label), right, bottom (x tick labels and
#: label), top without and with a title.
MARGINS = (0.95, 0.35, 0.55, 0.15, 0.5)
#: Gap between stacked axes, inches.
GAP = 0.12
#: Samples a line is drawn from at most (:func:`envelope`): two per pixel column of a 10 in
#: wide figure at :data:`DPI`, and more.
MAX_POINTS = 4000


def _plt() -> Any:
    """pyplot on the Agg backend (for callers that want pyplot; these figures do not use it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def new_figure(figsize: tuple[float, float]) -> Any:
    """A matplotlib ``Figure`` of ``figsize`` inches at :data:`DPI` on an Agg canvas (no pyplot;
    laid out at the resolution it is saved at, so the layout's text measures serve the draw)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def layout(fig: Any) -> None:
    """Place the axes of ``fig`` (one column) with the margins of :data:`MARGINS` in inches: room
    for the y tick labels and label on the left, the x ones at the bottom, a title on top (the
    figure's suptitle or an axes title), :data:`GAP` between stacked axes."""
    w, h = fig.get_size_inches()
    left, right, bottom, top, title = MARGINS
    titled = bool(fig.get_suptitle()) or any(ax.get_title() for ax in fig.axes)
    top = title if titled else top
    rows = max(1, len(fig.axes))
    avg = (h - bottom - top - (rows - 1) * GAP) / rows  # mean axes height, in
    fig.subplots_adjust(left=left / w, right=1.0 - right / w, bottom=bottom / h,
                        top=1.0 - top / h, hspace=GAP / avg if rows > 1 else 0.0)


def save(fig: Any, path: Path) -> Path:
    """Write ``fig`` (a :func:`new_figure`) as an RGB PNG at :data:`DPI` (:func:`png`, one
    draw): the figures are opaque, so these are the pixels of ``savefig``'s RGBA PNG without
    its alpha channel; returns ``path``."""
    canvas = fig.canvas
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    Path(path).write_bytes(png(rgba[..., :3], fig.dpi))
    return path


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def png(rgb: np.ndarray, dpi: float) -> bytes:
    """An 8-bit RGB PNG of ``rgb`` ((h, w, 3) uint8, top row first) at ``dpi`` (pHYs): every
    row PNG filter 2 ("Up": each byte minus the one above, modulo 256; the first row as it
    is), one IDAT at zlib level :data:`PNG_COMPRESS_LEVEL`."""
    h, w, _ = rgb.shape
    flat = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(h, 3 * w)
    rows = np.empty((h, 1 + 3 * w), np.uint8)
    rows[:, 0] = 2
    rows[0, 1:] = flat[0]
    np.subtract(flat[1:], flat[:-1], out=rows[1:, 1:])  # uint8: modulo 256
    ppm = round(dpi / 0.0254)  # pixels per metre
    return b"".join([b"\x89PNG\r\n\x1a\n",
                     _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)),
                     _chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)),
                     _chunk(b"IDAT", zlib.compress(rows.tobytes(), PNG_COMPRESS_LEVEL)),
                     _chunk(b"IEND", b"")])


def envelope(t: np.ndarray, y: np.ndarray, limit: int = MAX_POINTS
             ) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) of a line with at most about ``limit`` samples: unchanged when it has no more;
    else the first and last sample and the minimum and maximum of each of ``limit // 2``
    consecutive buckets, in time order (NaN samples are kept: a gap stays a gap)."""
    t = np.asarray(t)
    y = np.asarray(y)
    n = y.size
    if n <= limit or t.size != n:
        return t, y
    width = -(-n // (limit // 2))  # samples per bucket
    full = n // width * width
    blocks = y[:full].reshape(-1, width)
    base = np.arange(0, full, width)
    keep = [base + np.argmin(blocks, axis=1), base + np.argmax(blocks, axis=1),
            np.array([0, n - 1])]
    if full < n:
        tail = y[full:]
        keep.append(np.array([full + int(np.argmin(tail)), full + int(np.argmax(tail))]))
    nan = np.flatnonzero(np.isnan(y))
    idx = np.unique(np.concatenate([*keep, nan]))
    return t[idx], y[idx]


def line(ax: Any, t: np.ndarray, y: np.ndarray, *args: Any, **kwargs: Any) -> Any:
    """``ax.plot`` of the :func:`envelope` of (t, y)."""
    return ax.plot(*envelope(t, y), *args, **kwargs)


def shade(ax: Any, phs: Sequence[Phase]) -> None:
    """Every other phase shaded grey, full height (one collection: as ``axvspan`` each, with
    one artist to draw; the x range is not widened)."""
    from matplotlib.collections import PolyCollection

    spans = [[(p.start, 0.0), (p.start, 1.0), (p.end, 1.0), (p.end, 0.0)]
             for k, p in enumerate(phs) if k % 2]
    if spans:
        ax.add_collection(PolyCollection(spans, facecolors="0.9", edgecolors="0.9",
                                         zorder=0, transform=ax.get_xaxis_transform()),
                          autolim=False)


def phase_band(band: Any, phs: Sequence[Phase], arrange: bool = True) -> list[Any]:
    """Write each phase's name into ``band`` (an axes sharing x with the plots, its y hidden)
    at the phase's middle, in rows (:func:`arrange_labels`; unless not ``arrange``: the caller
    arranges them once the figure is laid out). Returns the Text artists."""
    from matplotlib.collections import LineCollection

    band.set_yticks([])
    for side in ("left", "right", "top"):
        band.spines[side].set_visible(False)
    lo, hi = band.get_xlim()
    texts = [band.text(min(max((p.start + p.end) / 2, lo), hi), 0.5, p.name, ha="center",
                       va="center", fontsize=LABEL_SIZE, clip_on=False) for p in phs]
    if len(phs) > 1:  # the phase boundaries, full height (as axvline each, one artist)
        band.add_collection(LineCollection([[(p.start, 0.0), (p.start, 1.0)] for p in phs[1:]],
                                           colors="0.6", linewidths=0.5,
                                           transform=band.get_xaxis_transform()),
                            autolim=False)
    if arrange:
        arrange_labels(band, texts)
    return texts


def arrange_labels(band: Any, texts: Sequence[Any]) -> int:
    """Put each label in the lowest row where its box (pixels, as laid out now) clears the
    labels already there by :data:`LABEL_PAD`; the band's y range becomes the rows used.
    Call again after the figure's layout changed. Returns the number of rows."""
    renderer = band.figure.canvas.get_renderer()
    right: list[float] = []  # per row: right edge of its last label, pixels
    rows = []
    boxes = [(t.get_window_extent(renderer), k, t) for k, t in enumerate(texts)]
    for box, _, t in sorted(boxes, key=lambda b: (b[0].x0, b[1])):
        row = next((r for r, x in enumerate(right) if box.x0 >= x + LABEL_PAD), len(right))
        if row == len(right):
            right.append(box.x1)
        right[row] = box.x1
        rows.append((t, row))
    n = max(1, len(right))
    for t, row in rows:
        t.set_y(n - row - 0.5)
    band.set_ylim(0, n)
    return n


def finish(fig: Any) -> Any:
    """Lay ``fig`` out (:func:`layout`) and arrange the phase band of its first axes for the
    final sizes."""
    layout(fig)
    band = fig.axes[0]
    if getattr(band, "_halo_band", False):
        arrange_labels(band, band.texts)
    return fig


def _figure_with_band(n_panels: int, phs: Sequence[Phase], t_range: tuple[float, float],
                      height: float) -> tuple[Any, Any, list[Any]]:
    """A figure: a phase band on top, ``n_panels`` axes sharing its time axis."""
    rows = max(1, _band_rows(tuple((p.name, p.start, p.end) for p in phs),
                             (float(t_range[0]), float(t_range[1]))))
    fig = new_figure((10, height + 0.18 * rows))
    axes = fig.subplots(n_panels + 1, 1, sharex=True,
                        gridspec_kw={"height_ratios": [0.25 * rows] + [3.0] * n_panels})
    band, panels = axes[0], list(axes[1:])
    band.set_xlim(*t_range)
    band._halo_band = True
    phase_band(band, phs, arrange=False)  # arranged by finish(), once laid out
    for ax in panels:
        shade(ax, phs)
        ax.grid(True, lw=0.3)
    panels[-1].set_xlabel("time [s]")
    return fig, band, panels


@lru_cache(maxsize=8)
def _band_rows(phs: tuple[tuple[str, float, float], ...], t_range: tuple[float, float]) -> int:
    """Rows :func:`phase_band` needs on a 10 in wide figure (a first layout, measured) for the
    phases (name, start, end); the figures of one flight share the answer."""
    from halo_ros.tools.analysis import Phase

    fig = new_figure((10, 1))
    ax = fig.subplots()
    ax.set_xlim(*t_range)
    fig.subplots_adjust(left=0.08, right=0.97)
    phase_band(ax, [Phase(*p) for p in phs])
    return round(ax.get_ylim()[1])


def label_boxes(texts: Sequence[Any]) -> list[Any]:
    """The window extents (pixels) of ``texts`` as drawn now."""
    renderer = texts[0].figure.canvas.get_renderer() if texts else None
    return [t.get_window_extent(renderer) for t in texts]


def overlapping(boxes: Sequence[Any]) -> list[tuple[int, int]]:
    """Index pairs of boxes that overlap (touching edges do not)."""
    out = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            if a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1:
                out.append((i, j))
    return out


def flight_panels(data: FlightData, s: ErrorSeries, phs: Sequence[Phase]) -> Any:
    """Fig. 12 style: position error xyz, attitude error rpy, joint angles; phase band."""
    deg = 180.0 / math.pi
    fig, _, axes = _figure_with_band(3, phs, data.t_range, 8.0)
    xyz, rpy = ("x", "y", "z"), ("roll", "pitch", "yaw")
    for i in range(3):
        line(axes[0], s.t, s.pos_err[:, i], label=xyz[i], lw=1)
        line(axes[1], s.t, s.att_err[:, i] * deg, label=rpy[i], lw=1)
    for j in range(data.q.shape[1]):
        line(axes[2], data.joint_t, data.q[:, j] * deg, label=f"q{j + 1}", lw=1)
    axes[0].set_ylabel("position error [m]")
    axes[1].set_ylabel("attitude error [deg]")
    axes[2].set_ylabel("joint angle [deg]")
    for k, ax in enumerate(axes):
        ax.legend(loc="upper right", fontsize=7, ncol=4 if k == 2 else 3)
    name = Path(data.source).name if data.source else ""
    fig.suptitle(f"Flight (Fig. 12 style){': ' + name if name else ''}")
    return finish(fig)


def thrust_panels(data: FlightData, phs: Sequence[Phase]) -> Any | None:
    """Rotor thrusts (N) with the limits; phase band."""
    if not data.thrust_t.size:
        return None
    fig, _, (ax,) = _figure_with_band(1, phs, data.t_range, 4.0)
    for j in range(data.thrusts.shape[1]):
        line(ax, data.thrust_t, data.thrusts[:, j], lw=0.8, label=f"f{j + 1}")
    for lim in (data.robot.thrust_min, data.robot.thrust_max):
        ax.axhline(lim, color="k", ls="--", lw=0.8)
    ax.set_ylabel("rotor thrust [N]")
    ax.legend(loc="center right", fontsize=7, ncol=8)
    return finish(fig)


def thrust_fraction_figure(data: FlightData, phs: Sequence[Phase]) -> Any | None:
    """Each rotor's command / ``thrust_max`` over time; phase band."""
    if not data.thrust_t.size:
        return None
    fig, _, (ax,) = _figure_with_band(1, phs, data.t_range, 4.0)
    top = data.robot.thrust_max
    for j in range(data.thrusts.shape[1]):
        line(ax, data.thrust_t, data.thrusts[:, j] / top, lw=0.8, label=f"rotor {j + 1}")
    ax.axhline(data.robot.thrust_min / top, color="k", ls="--", lw=0.8)
    ax.axhline(1.0, color="k", ls="--", lw=0.8)
    ax.set_ylabel("thrust / thrust_max")
    ax.legend(loc="upper right", fontsize=7, ncol=8)
    fig.suptitle("Rotor thrust fraction (1 = saturated)")
    return finish(fig)


def form_metrics_figure(data: FlightData, s: ErrorSeries, phs: Sequence[Phase]) -> Any | None:
    """Closure error (mm) and the smallest guard gap (cm) over time; phase band."""
    if not s.tq.size:
        return None
    fig, _, axes = _figure_with_band(2, phs, data.t_range, 6.0)
    line(axes[0], s.tq, s.closure_xy * 1e3, lw=1, label="|closure (x, y)|")
    axes[0].set_ylabel("closure error [mm]")
    line(axes[1], s.tq, s.circle_gap * 100.0, lw=1, label="min guard gap")
    axes[1].axhline(0.0, color="r", ls="--", lw=0.8, label="guards touch")
    axes[1].set_ylabel("guard gap [cm]")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=7)
    fig.suptitle("Ring closure and guard clearance")
    return finish(fig)


def _bools(rows: list) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([t for t, _ in rows], float),
            np.array([bool(m.data) for _, m in rows], bool))


def payload_figure(data: FlightData, phs: Sequence[Phase], object_mass: float | None
                   ) -> Any | None:
    """Payload estimate (kg) against the simulator's truth; phase band. None without
    ``flight_controller/payload_estimate`` messages."""
    rows = data.series.get(PAYLOAD_TOPIC) or []
    if not rows:
        return None
    g = data.robot.gravity
    t = np.array([r[0] for r in rows], float)
    m = np.array([math.sqrt(w.wrench.force.x ** 2 + w.wrench.force.y ** 2
                            + w.wrench.force.z ** 2) / g for _, w in (r for r in rows)])
    fig, _, (ax,) = _figure_with_band(1, phs, data.t_range, 4.0)
    line(ax, t, m, lw=1, label="estimate (flight_controller)")
    held = data.series.get("simulator/grasped") or []
    if held and object_mass is not None:
        tg, on = _bools(held)
        tt = np.concatenate([[data.t_range[0]], tg, [data.t_range[1]]])
        vv = np.concatenate([[0.0], np.where(on, object_mass, 0.0), [0.0]])
        vv[-1] = vv[-2]
        ax.step(tt, vv, where="post", color="k", ls="--", lw=1,
                label="truth: object mass while the simulator has it grasped")
    elif object_mass is not None:
        ax.axhline(object_mass, color="k", ls=":", lw=1, label="object mass (config)")
    ax.set_ylabel("payload mass [kg]")
    ax.legend(loc="upper left", fontsize=7)
    fig.suptitle("Payload estimate against the simulator's truth")
    return finish(fig)


def _outline(rows: list) -> np.ndarray | None:
    """The last PolygonStamped's points (k, 2) of ``rows``."""
    if not rows:
        return None
    pts = rows[-1][1].polygon.points
    return np.array([[p.x, p.y] for p in pts], float) if len(pts) else None


def _at(t_src: np.ndarray, t: float) -> int:
    return max(0, int(np.searchsorted(t_src, t, side="right")) - 1)


def _world_xy(data: FlightData, t: float, body_xy: np.ndarray) -> np.ndarray:
    """Body-frame (k, 2) points in world (x, y) at time ``t`` (the latest odom)."""
    from halo_ros.tools.analysis import quat_to_matrix

    k = _at(data.odom_t, t)
    R = quat_to_matrix(data.base_quat[k])
    pts = np.c_[body_xy, np.zeros(len(body_xy))]
    return (data.base_pos[k] + pts @ R.T)[:, :2]


def top_view_figure(data: FlightData, phs: Sequence[Phase], s: ErrorSeries | None = None
                    ) -> Any | None:
    """Top view (x, y in ``world``): CoG path, ring at the key forms, object, grasp points.
    ``s``: the flight's :func:`~halo_ros.tools.analysis.error_series` (its CoG per joint
    sample), when the caller has it."""
    if not data.odom_t.size or not data.joint_t.size:
        return None
    from matplotlib.patches import Circle

    from halo_ros.tools.analysis import _hold_index, error_series, quat_to_matrix

    model = RobotModel(data.robot)
    fig = new_figure((8, 8))
    ax = fig.subplots()
    iq = _hold_index(data.joint_t, data.odom_t)
    ok = iq >= 0
    R = quat_to_matrix(data.base_quat[ok])
    cog = (s or error_series(data)).cog
    cog_w = data.base_pos[ok] + np.einsum("nij,nj->ni", R, cog[iq[ok]])
    ax.plot(cog_w[:, 0], cog_w[:, 1], lw=1, color="C0", label="CoG path")
    key = [p for p in phs if p.name.startswith("transform")]
    for k, p in enumerate(key):
        t = p.end
        q = data.q[_at(data.joint_t, t)]
        kin = model.kinematics(q)
        ring = _world_xy(data, t, kin.joints)
        c = f"C{(k % 8) + 1}"
        ax.plot(ring[:, 0], ring[:, 1], "-o", ms=2, lw=1.2, color=c,
                label=p.name.replace("transform: ", "form: "))
        centres = _world_xy(data, t, kin.rotors)
        for x, y in centres:
            ax.add_patch(Circle((x, y), data.robot.guard_radius, fill=False, lw=0.4,
                                color=c))
    obj = _outline(data.series.get(OBJECT_TOPIC) or []) \
        if data.series.get(OBJECT_TOPIC) else _outline(data.series.get("simulator/object") or [])
    if obj is not None:
        closed = np.vstack([obj, obj[:1]])
        ax.fill(closed[:, 0], closed[:, 1], color="0.8", alpha=0.6, label="object")
    t_grasp = _grasp_time(data, phs)
    if t_grasp is not None:
        q = data.q[_at(data.joint_t, t_grasp)]
        ring = _world_xy(data, t_grasp, model.kinematics(q).joints)
        ax.plot(ring[:, 0], ring[:, 1], "--", lw=1, color="k", label="ring at the grasp")
        g = _world_xy(data, t_grasp, model.gripper_points(q))
        ax.plot(g[:, 0], g[:, 1], "kx", ms=7, mew=1.5, label="grasp points")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (world) [m]")
    ax.set_ylabel("y (world) [m]")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=7)
    ax.set_title("Top view: path, ring at the key forms, object, grasp points")
    return finish(fig)


def _grasp_time(data: FlightData, phs: Sequence[Phase]) -> float | None:
    held = data.series.get("simulator/grasped") or []
    for t, m in held:
        if m.data:
            return float(t)
    for p in phs:
        if p.name == "grasp":
            return p.start
    return None


def write_figures(data: FlightData, out: Path, s: ErrorSeries, phs: Sequence[Phase],
                  object_mass: float | None = None) -> list[Path]:
    """Save the figures of this module that the data allows (module docstring)."""
    written = []
    for name, fig in (("top_view.png", top_view_figure(data, phs, s)),
                      ("form_metrics.png", form_metrics_figure(data, s, phs)),
                      ("payload.png", payload_figure(data, phs, object_mass)),
                      ("thrust_fraction.png", thrust_fraction_figure(data, phs))):
        if fig is None:
            continue
        written.append(save(fig, out / name))
    return written


def compare_figure(flights: Sequence[tuple[str, FlightData, ErrorSeries]]) -> Any:
    """|CoG error| (cm) and yaw error (deg) of each flight over the time since its first phase
    mark (its first sample without marks), overlaid."""
    fig = new_figure((10, 6))
    axes = fig.subplots(2, 1, sharex=True)
    for label, data, s in flights:
        t0 = data.phase_marks[0][0] if data.phase_marks else data.t_range[0]
        axes[0].plot(s.t - t0, np.linalg.norm(s.pos_err, axis=1) * 100.0, lw=1, label=label)
        axes[1].plot(s.t - t0, s.att_err[:, 2] * 180.0 / math.pi, lw=1, label=label)
    axes[0].set_ylabel("|CoG - target| [cm]")
    axes[1].set_ylabel("yaw error [deg]")
    axes[1].set_xlabel("time since the first phase mark [s]")
    for ax in axes:
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper right", fontsize=7)
    fig.suptitle("Two flights compared")
    return finish(fig)
