"""The report's figures read back through their artists: shared scales, titles naming the run,
labels that no line covers, zero told from missing, outlines that leave the class fill visible."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgb

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from reports import analysis, plots
from reports.tables import Run
from tests.plot_helpers import figures  # noqa: F401 (the fixture)
from tests.test_reports import summary
from tests.test_results_api import runs  # noqa: F401 (the scored runs fixture)

P = load_protocol()


@pytest.fixture
def report_figures(runs, figures, tmp_path):  # noqa: F811
    d, _ = runs
    assert main(["report", str(d / "runs" / "a"), str(d / "runs" / "b"), "--out", str(tmp_path / "rep"),
                 "--gt", str(d / "gt"), "--predictions", str(d / "b.pkl")]) == 0
    return figures


def test_errors_rows_share_one_gain_axis_from_zero(report_figures):
    fig = report_figures["errors.png"]
    gain_axes = [ax for ax in fig.axes if "gain" in ax.get_xlabel()]
    assert len(gain_axes) == 2
    ranges = {ax.get_xlim() for ax in gain_axes}
    assert len(ranges) == 1
    lo, hi = ranges.pop()
    widths = [bar.get_width() for ax in gain_axes for bar in ax.patches]
    assert lo <= min(0, *widths) and hi > max(widths) > 0
    count_axes = [ax for ax in fig.axes if ax.get_ylabel().startswith("count")]
    assert len({ax.get_ylim() for ax in count_axes}) == 1


def test_errors_axis_of_an_all_zero_run_starts_at_zero(runs, figures):  # noqa: F811
    import dataclasses
    import json

    from guide_bench import results

    d, _ = runs
    r = results.load(d / "runs" / "a")
    a = json.loads(json.dumps(r.runs[0].analysis))
    for typ in a["errors"]["dmAP_occ"]:
        for s in a["errors"]["dmAP_occ"][typ]:
            a["errors"]["dmAP_occ"][typ][s] = 0.0
    zero = results.Results([dataclasses.replace(r.runs[0], analysis=a)])
    analysis.plot_errors(zero, "errors.png")
    ax = next(ax for ax in figures["errors.png"].axes if "gain" in ax.get_xlabel())
    assert ax.get_xlim() == (0.0, 1.0)  # not -0.04..0.04 for a gain


def test_bev_titles_name_whose_predictions(report_figures):
    for name in ("bev_sample.png", "bev_worst_1.png"):
        fig = report_figures[name]
        assert "predictions of b " in fig._suptitle.get_text()
        assert fig.axes[1].get_title().startswith("b: ")
        assert fig.axes[0].get_title().startswith("GT: ")


def test_bev_outlines_lie_over_the_fill_one_column_outside_and_classes_are_not_grey(report_figures):
    fig = report_figures["bev_sample.png"]
    ax = fig.axes[0]
    background, fill = ax.images
    assert background.get_zorder() < fill.get_zorder()
    lines = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert lines and all(c.get_zorder() > fill.get_zorder() for c in lines)
    assert fill.get_array()[..., 3].max() == 1 and fill.get_array()[..., 3].min() == 0  # see-through
    grey = np.array(plots.OUTSIDE_CAMERA)
    for colour in plots.CLASS_PALETTE:
        assert np.linalg.norm(np.array(to_rgb(colour)) - grey) > 0.3, colour


def test_bev_outline_is_the_grown_footprint_boundary():
    shape, grid = (4, 5, 2), ((0.0, 0.0, 0.0), (2.0, 2.5, 1.0))   # 0.5 m voxels
    vox = np.array([(1 * 5 + 2) * 2])                                # column x index 1, y index 2
    segs = plots.outline_segments(vox, shape, grid, grow=1)
    # grown to x indices 0..2, y indices 1..3: the square x in [0, 1.5] m, y in [0.5, 2.0] m
    ys, xs = segs[..., 0], segs[..., 1]
    assert len(segs) == 4 * 3 and ys.min() == 0.5 and ys.max() == 2.0 and xs.min() == 0.0 and xs.max() == 1.5
    on_edge = np.isclose(ys, 0.5) | np.isclose(ys, 2.0) | np.isclose(xs, 0.0) | np.isclose(xs, 1.5)
    assert on_edge.all()  # nothing runs along the instance's own column x [0.5, 1], y [1, 1.5]
    # at the grid's edge the grown footprint goes past it (drawn outside the view)
    corner = plots.outline_segments(np.array([0]), shape, grid, grow=1)
    assert corner[..., 1].min() == -0.5 and corner[..., 0].min() == -0.5


def test_ap_by_distance_counts_sit_above_every_line(report_figures):
    fig = report_figures["ap_by_distance.png"]
    for ax in fig.axes:
        ys = [y for line in ax.get_lines() for y in np.asarray(line.get_ydata(), float) if np.isfinite(y)]
        counts = [t for t in ax.texts if t.get_text().startswith("n=")]
        assert counts, ax.get_title()
        assert all(t.get_position()[1] == analysis.COUNT_Y for t in counts)
        lo, hi = analysis.COUNT_BAND
        assert max(ys, default=0) < lo < analysis.COUNT_Y < hi == ax.get_ylim()[1]


def test_per_class_ap_keeps_small_bars_visible_and_tells_zero_from_missing(figures):  # noqa: F811
    base = summary(0, boxes=False)
    model = summary(1, boxes=False, bootstrap=False)
    for per_t in model["occupancy"]["AP"].values():
        for t in per_t:
            per_t[t] = None if per_t[t] is None else 0.04 * per_t[t]  # AP 0.4-2.4 x100
    model["occupancy"]["AP"]["car"]["0.1"] = 0.0
    plots.plot_per_class_ap([Run("baseline", base), Run("model", model)], "per_class_ap.png", P)
    ax = figures["per_class_ap.png"].axes[0]
    assert ax.get_yscale() == "function" and "square-root" in ax.get_ylabel()
    bars = ax.containers
    model_bars = bars[1].patches
    # on a square-root axis a bar of AP 1 is a tenth of one of AP 100 (not a hundredth)
    y = ax.transData.transform([[0, 0], [0, 1], [0, 100]])[:, 1]
    assert (y[1] - y[0]) / (y[2] - y[0]) == pytest.approx(0.1)
    assert model_bars[0].get_height() == 0.0
    texts = [(t.get_text(), t.get_position()[0]) for t in ax.texts]
    car_x = model_bars[0].get_x() + model_bars[0].get_width() / 2
    bus = P.detection_classes.index("bus")
    assert (plots.ZERO_MARK, car_x) in texts
    assert [x for s, x in texts if s == plots.MISSING_MARK] == pytest.approx(
        [b[bus].get_x() + b[bus].get_width() / 2 for b in (bars[0].patches, model_bars)])
    # comparable runs keep a linear axis
    plots.plot_per_class_ap([Run("a", base), Run("b", summary(2, boxes=False))], "linear.png", P)
    assert figures["linear.png"].axes[0].get_yscale() == "linear"


def test_loss_curve_says_how_it_is_smoothed_and_labels_its_axes():
    torch = pytest.importorskip("torch")  # noqa: F841
    from guide_bench.model.train_log import curve_figure

    def rows(n):
        return [{"step": str(i + 1), "lr": "0.1", "grad_norm": "1", "steps_per_s": "2", "depth": "0.5",
                 "total": str(1.0 / (i + 1))} for i in range(n)]

    fig = curve_figure(rows(40))
    assert fig.axes[0].get_title() == "total loss (per step)"
    assert np.array_equal(fig.axes[0].get_lines()[0].get_ydata(), [1.0 / (i + 1) for i in range(40)])
    assert fig.axes[0].get_ylabel() == "loss" and fig.axes[1].get_ylabel() == "loss (log scale)"
    plots.plt.close(fig)
    fig = curve_figure(rows(200))
    assert fig.axes[0].get_title() == "total loss (moving mean over 4 steps)"
    want = np.convolve([1.0 / (i + 1) for i in range(200)], np.ones(4) / 4, mode="valid")
    assert np.allclose(fig.axes[0].get_lines()[0].get_ydata(), want, rtol=0, atol=1e-15)
    plots.plt.close(fig)
