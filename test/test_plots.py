"""The analysis's PNGs on a synthetic bag: each written and labelled, the phase labels clear of
each other (renderer extents), the payload truth, ``halo_analyze --compare``."""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from halo_ros.core.config import RobotParams
from halo_ros.tools import analysis, plots
from halo_ros.tools.analysis import error_series, load_flight, phases, plot_flight
from halo_ros.tools.lockstep import BagTap

plt = plots._plt()  # pyplot on the Agg backend

ROBOT = RobotParams()
OCT = np.full(8, 2 * math.pi / 8)
#: Many short phases with long names: the labels must stack to stay apart.
PHASES = [(0.0, "takeoff"), (4.0, "hover"), (5.0, "transform: octagon (1/4)"),
          (5.4, "transform: oval (2/4)"), (5.8, "transform: bean (3/4)"),
          (6.2, "transform: octagon (4/4)"), (6.5, "optimize form"),
          (6.6, "transform: grasp form"), (7.5, "fly to object"), (11.0, "descend"),
          (12.0, "grasp"), (12.1, "payload feed-forward"), (12.2, "lift"),
          (13.0, "hover with object"), (17.0, "put down"), (17.5, "release"),
          (18.0, "land"), (19.5, "disarm"), (19.6, "done")]
MASS = 1.25


def write_bag(path: Path, yaw_wobble: float = 0.0) -> Path:
    """A 20 s flight: x from 0 to 1.4 m at 1 m height, the octagon, the phases above, the
    payload estimate rising after the grasp, the object held from 12 to 17.5 s."""
    tap = BagTap(path, ROBOT.n_links)
    ns = 1_000_000_000
    outline = np.array([[1.0, -0.5], [2.0, -0.5], [2.0, 0.5], [1.0, 0.5]])
    tap.polygon(0, outline, 0.05)
    marks = iter(PHASES)
    nxt = next(marks)
    held = None
    for k in range(1000):  # 50 Hz
        t = k * 0.02
        t_ns = round(t * ns)
        while nxt is not None and nxt[0] <= t:
            tap.string("/mission/phase", t_ns, nxt[1])
            nxt = next(marks, None)
        yaw = yaw_wobble * math.sin(t)
        q = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        pos = np.array([1.4 * t / 20.0 - 0.4, -0.9, 1.0])
        tap.odom(t_ns, t_ns, pos, q, np.zeros(3), np.zeros(3))
        tap.joints("/joint_states", t_ns, OCT + 0.01 * math.sin(t))
        tap.pose("/target_pose", t_ns, pos + np.array([0.4, 0.9, 0.0]), [0, 0, 0, 1])
        tap.thrusts(t_ns, np.full(8, 8.0 + math.sin(t)), None)
        if k % 5 == 0:
            m = MASS * min(1.0, max(0.0, t - 12.0)) if t < 17.5 else 0.0
            tap.wrench("/flight_controller/payload_estimate", t_ns,
                       np.array([0.0, 0.0, -m * ROBOT.gravity, 0.0, 0.0, 0.0]))
        on = 12.0 <= t < 17.5
        if on != held:
            tap.boolean("/simulator/grasped", t_ns, on)
            held = on
    tap.close()
    return path


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("plots") / "flight")


@pytest.fixture(scope="module")
def data(bag):
    return load_flight(bag, ROBOT)


EXPECTED = {"flight.png", "thrusts.png", "top_view.png", "form_metrics.png", "payload.png",
            "thrust_fraction.png", "hover_object.png"}


def test_every_png_is_written_and_readable(data, tmp_path):
    paths = plot_flight(data, tmp_path, object_mass=MASS)
    assert {p.name for p in paths} == EXPECTED
    for p in paths:
        assert p.stat().st_size > 10_000, p
        img = mpimg.imread(p)
        assert img.shape[0] > 300 and img.shape[1] > 500, p
        assert img[..., :3].std() > 0.05, f"{p.name} is blank"


#: The figures of plot_flight by name: (data, error series, phases) -> Figure.
FIGURES = {
    "flight": lambda d, s, phs: plots.flight_panels(d, s, phs),
    "thrusts": lambda d, s, phs: plots.thrust_panels(d, phs),
    "top_view": lambda d, s, phs: plots.top_view_figure(d, phs),
    "form_metrics": lambda d, s, phs: plots.form_metrics_figure(d, s, phs),
    "payload": lambda d, s, phs: plots.payload_figure(d, phs, MASS),
    "thrust_fraction": lambda d, s, phs: plots.thrust_fraction_figure(d, phs),
}


def _figure(data, name: str):
    """The figure ``name`` of ``data`` (only that one is drawn)."""
    return FIGURES[name](data, error_series(data), phases(data))


def _figures(data):
    s, phs = error_series(data), phases(data)
    return {name: make(data, s, phs) for name, make in FIGURES.items()}


def test_every_axes_is_labelled(data):
    for name, fig in _figures(data).items():
        axes = [ax for ax in fig.axes if not getattr(ax, "_halo_band", False)]
        assert axes, name
        for ax in axes:
            assert ax.get_ylabel().strip(), f"{name}: an axes without a y label"
        assert any(ax.get_xlabel().strip() for ax in axes), f"{name}: no x label"
        plt.close(fig)


@pytest.mark.slow
def test_the_phase_labels_do_not_overlap(data):
    for name in ("flight", "thrusts", "form_metrics", "payload", "thrust_fraction"):
        fig = _figure(data, name)
        band = fig.axes[0]
        assert getattr(band, "_halo_band", False)
        texts = band.texts
        assert [t.get_text() for t in texts] == [n for _, n in PHASES]
        fig.canvas.draw()
        boxes = plots.label_boxes(texts)
        assert plots.overlapping(boxes) == [], name
        fig_box = fig.bbox
        for b in boxes:  # inside the figure
            assert b.x0 >= fig_box.x0 - 1 and b.x1 <= fig_box.x1 + 1
            assert b.y0 >= fig_box.y0 and b.y1 <= fig_box.y1
        assert band.get_ylim()[1] >= 2  # these phases do need more than one row
        plt.close("all")


def test_the_overlap_check_finds_labels_in_one_row(data):
    fig = _figure(data, "flight")
    texts = fig.axes[0].texts
    for t in texts:
        t.set_y(0.5)  # what a single row of labels would be
    fig.canvas.draw()
    assert plots.overlapping(plots.label_boxes(texts))
    plt.close("all")


def test_the_payload_figure_has_the_estimate_and_the_truth(data):
    fig = plots.payload_figure(data, phases(data), MASS)
    ax = fig.axes[1]
    est, truth = ax.get_lines()[:2]
    t, m = est.get_xdata(), est.get_ydata()
    assert m[(t > 13.5) & (t < 17.0)] == pytest.approx(MASS, abs=1e-6)
    tt, mm = truth.get_xdata(), truth.get_ydata()
    assert mm[np.searchsorted(tt, 14.0, side="right") - 1] == pytest.approx(MASS)
    assert mm[np.searchsorted(tt, 18.0, side="right") - 1] == 0.0
    plt.close(fig)


def test_the_top_view_shows_path_forms_object_and_grasp_points(data):
    fig = plots.top_view_figure(data, phases(data))
    ax = fig.axes[0]
    labels = [h.get_label() for h in ax.get_legend().legend_handles]
    assert "CoG path" in labels and "object" in labels and "grasp points" in labels
    assert sum(lb.startswith("form: ") for lb in labels) == 5  # the key forms
    grasp = next(ln for ln in ax.get_lines() if ln.get_label() == "grasp points")
    assert len(grasp.get_xdata()) == len(ROBOT.gripper_links)
    plt.close(fig)


@pytest.mark.slow
def test_compare_overlays_two_flights(bag, tmp_path):
    other = write_bag(tmp_path / "other", yaw_wobble=0.05)
    out = tmp_path / "cmp"
    assert analysis.main(["--compare", str(bag), str(other), "-o", str(out)]) == 0
    png = out / "compare.png"
    assert png.stat().st_size > 10_000
    a, b = load_flight(bag, ROBOT), load_flight(other, ROBOT)
    fig = plots.compare_figure([("flight", a, error_series(a)), ("other", b, error_series(b))])
    for ax in fig.axes:
        assert [ln.get_label() for ln in ax.get_lines()] == ["flight", "other"]
        assert ax.get_ylabel()
    yaw_a, yaw_b = (ln.get_ydata() for ln in fig.axes[1].get_lines())
    assert np.max(np.abs(yaw_a)) < 1e-6 < np.max(np.abs(yaw_b))  # two different series
    plt.close(fig)


def test_compare_needs_two_bags_and_no_single_one(bag, capsys):
    with pytest.raises(SystemExit) as e:
        analysis.main([str(bag), "--compare", str(bag), str(bag)])
    assert e.value.code == 2


def _extremes_kept(t, y, td, yd, buckets):
    """Every bucket's minimum and maximum (by the decimated series' own bucket width) and the
    first and last sample are among the decimated samples."""
    kept = set(zip(td.tolist(), yd.tolist(), strict=True))
    width = -(-len(y) // buckets)
    for k in range(0, len(y), width):
        seg = slice(k, k + width)
        for i in (int(np.argmin(y[seg])), int(np.argmax(y[seg]))):
            if (t[seg][i], y[seg][i]) not in kept:
                return False
    return (t[0], y[0]) in kept and (t[-1], y[-1]) in kept


def test_long_lines_are_drawn_from_their_envelope():
    """A 15 k sample line with one-sample spikes: at most about MAX_POINTS samples, in time
    order, every bucket's extreme kept (the spikes), a short line unchanged; a plain stride
    (the planted decimation) loses the spikes and the check says so."""
    rng = np.random.default_rng(4)
    t = np.arange(15_000) * 0.005
    y = rng.normal(0.0, 0.01, t.size)
    y[[123, 7_777, 14_998]] = [1.0, -2.0, 3.0]
    td, yd = plots.envelope(t, y)
    assert len(td) <= plots.MAX_POINTS + 4 and np.all(np.diff(td) > 0)
    assert yd.max() == 3.0 and yd.min() == -2.0 and 1.0 in yd
    assert _extremes_kept(t, y, td, yd, plots.MAX_POINTS // 2)
    stride = slice(None, None, 4)
    assert not _extremes_kept(t, y, t[stride], y[stride], plots.MAX_POINTS // 2)
    ts, ys = plots.envelope(t[:500], y[:500])
    assert ts is not None and np.array_equal(ys, y[:500]) and np.array_equal(ts, t[:500])
    gap = y.copy()
    gap[5_000] = np.nan
    assert np.isnan(plots.envelope(t, gap)[1]).sum() == 1  # a gap stays a gap


def test_save_writes_the_pixels_of_a_default_level_png(tmp_path):
    """The fast zlib level and the dropped alpha channel change the file, not the image: the
    RGB of savefig's default-level RGBA PNG, whose alpha is opaque everywhere; a figure
    drawn differently (the planted change: one line wider) differs."""
    fig = plots.new_figure((4, 3))
    ax = fig.subplots()
    t = np.linspace(0.0, 10.0, 500)
    (ln,) = ax.plot(t, np.sin(t), lw=1, label="sin")
    ax.legend()
    fast = plots.save(fig, tmp_path / "fast.png")
    fig.savefig(tmp_path / "default.png", dpi=plots.DPI)
    a, b = mpimg.imread(fast), mpimg.imread(tmp_path / "default.png")
    assert a.shape == (3 * plots.DPI, 4 * plots.DPI, 3)
    assert b.shape == (3 * plots.DPI, 4 * plots.DPI, 4) and np.all(b[..., 3] == 1.0)
    assert np.array_equal(a, b[..., :3])
    assert fast.stat().st_size != (tmp_path / "default.png").stat().st_size  # another file
    ln.set_linewidth(2)
    c = mpimg.imread(plots.save(fig, tmp_path / "wider.png"))
    assert not np.array_equal(a, c)


def _decoded(path: Path) -> np.ndarray:
    """The 8-bit pixels of a PNG as matplotlib reads it."""
    return np.round(mpimg.imread(path) * 255.0).astype(np.uint8)


def test_png_decodes_to_its_pixels(tmp_path):
    """plots.png: a random RGB image (every byte value, rows differing by wrapping steps) and a
    flat one decode to the same pixels, 8-bit RGB, with the dpi asked in pHYs; the rows' filter
    is in the file (the planted change, the filter bytes set to 0 = None over the Up-filtered
    data, decodes to other pixels)."""
    rng = np.random.default_rng(3)
    for rgb in (rng.integers(0, 256, (37, 53, 3), dtype=np.uint8),
                np.full((5, 7, 3), 255, np.uint8)):
        data = plots.png(rgb, 110.0)
        path = tmp_path / "x.png"
        path.write_bytes(data)
        assert np.array_equal(_decoded(path), rgb)
        k = data.index(b"pHYs")
        assert struct.unpack(">IIB", data[k + 4:k + 13]) == (4331, 4331, 1)  # 110 / 0.0254
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    flat = rgb.reshape(37, -1)
    rows = np.concatenate([np.zeros((37, 1), np.uint8),
                           np.vstack([flat[:1], flat[1:] - flat[:-1]])], axis=1)
    planted = b"".join([b"\x89PNG\r\n\x1a\n",
                        plots._chunk(b"IHDR", struct.pack(">IIBBBBB", 53, 37, 8, 2, 0, 0, 0)),
                        plots._chunk(b"IDAT", zlib.compress(rows.tobytes(), 1)),
                        plots._chunk(b"IEND", b"")])
    (tmp_path / "p.png").write_bytes(planted)
    assert not np.array_equal(_decoded(tmp_path / "p.png"), rgb)
