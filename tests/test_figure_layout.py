"""Issue 24 item 5: the five figure defects a reviewer would send back, each with a layout check drawn on the
canvas (``tests/legendcheck.py``): eigenvalue tick labels that collide and poles cut by the axes' edge, a fast mode
that flattens the comparison's other eigenvalues, comparison legends that leave the figure, an empty 0-1 colour
bar when no sweep point reached tolerance, and an output label that reads joint names as angles."""

from __future__ import annotations

import dataclasses
import shutil

import h5py
import numpy as np
import pytest
from legendcheck import clipped_markers, legend_overlaps, legends_outside_figure, tick_label_overlaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from test_report import AX2, make_sweep, write_stability

from ilcrun.report import COMPARE_FIGURES, load_run, load_sweep, plot_sweep_heatmap, plot_sweep_line
from ilcrun.report.compare import run_labels
from ilcrun.report.run_figures import FIGURES, output_label

# a slow pair near zero, a lightly damped pair, a fast real pole and a fast pair at 3140i (the comparison's defect)
WIDE_OPEN = np.array([-0.0004 + 1.2j, -0.0004 - 1.2j, -3140.0, 0.002])
WIDE_CLOSED = np.array([-2.1 + 4.6j, -2.1 - 4.6j, -3000.0 + 3140j, -3000.0 - 3140j])


def _wide(path):
    write_stability(path)
    with h5py.File(path, "a") as f:
        g = f["stability"]
        for k, v in dict(eig_open=WIDE_OPEN, eig_closed=WIDE_CLOSED,
                         eig_closed_linear_counterpart=WIDE_CLOSED * 1.01).items():
            del g[k]
            g.create_dataset(k, data=v)


@pytest.fixture
def wide_run(short_run, tmp_path):
    p = tmp_path / "wide.h5"
    shutil.copyfile(short_run, p)
    _wide(p)
    return load_run(p)


# ---------------------------------------------------------------------------------------------- the checks


def test_layout_checks_find_the_defects():
    """The helpers themselves: colliding tick labels and a marker on the axes' edge are reported."""
    fig = Figure(figsize=(3, 2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot([0.0, 1.0], [0.0, 1.0], "o", ms=8)
    ax.set_xticks([0.5, 0.501], ["-0.001", "0.001"])
    ax.set_xlim(0, 1)
    assert tick_label_overlaps(fig) and clipped_markers(fig)
    ax.set_xticks([0.2, 0.8], ["-0.001", "0.001"])
    ax.set_xlim(-0.1, 1.1)
    ax.set_ylim(-0.1, 1.1)
    assert not tick_label_overlaps(fig) and not clipped_markers(fig)
    fig.legend(["a very long label that cannot fit into a three inch wide figure at all"], loc="lower left",
               bbox_to_anchor=(-0.2, 0))
    assert legends_outside_figure(fig)


# ---------------------------------------------------------------------------------------------- (5) output label


def test_output_label_names_the_joint_angles(short_run):
    run = load_run(short_run)
    assert run.output_expr(0) == "q_shoulder + q_elbow"
    fig = FIGURES["b_tracking"].figure(run)
    assert fig.axes[0].get_ylabel() == r"$y = q_\mathrm{shoulder} + q_\mathrm{elbow}$ [rad]"  # q with subscripts
    assert tick_label_overlaps(fig) == []
    # a name math text cannot take stays plain text; a sum too long for the axis is left to the table
    odd = dataclasses.replace(run, joint_names=["a$b", "elbow"])
    assert output_label(odd, 0, 1) == r"y = q_a\$b + q_elbow [rad]"
    long = dataclasses.replace(run, joint_names=["a_very_long_shoulder_joint", "an_equally_long_elbow_joint"])
    assert output_label(long, 0, 1) == "y [rad]"


# ---------------------------------------------------------------------------------------------- (4) heatmap


def test_heatmap_without_any_point_at_tolerance_says_so(tmp_path):
    p = tmp_path / "none.h5"
    tab = make_sweep(p, AX2, [[-1.0, -0.5, 0.25], [0.3, 0.9]])
    tab["iterations_to_tol"] = -1
    with h5py.File(p, "a") as f:
        f["table"][...] = tab
    fig = plot_sweep_heatmap(load_sweep(p), *AX2, metric="iterations_to_tol")
    assert len(fig.axes) == 1, "no colour bar over no value"
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert "no point reached tolerance" in texts
    # with points at tolerance: the colour bar, integer ticks within the trials found, no note
    q = tmp_path / "some.h5"
    make_sweep(q, AX2, [[-1.0, -0.5, 0.25], [0.3, 0.9]])
    fig = plot_sweep_heatmap(load_sweep(q), *AX2, metric="iterations_to_tol")
    assert len(fig.axes) == 2 and "no point reached tolerance" not in [t.get_text() for t in fig.axes[0].texts]



def test_sweep_line_without_any_point_at_tolerance_says_so(tmp_path):
    """One varied axis: no bare 0-1 y axis either, and the x tick labels of nine values do not touch."""
    p = tmp_path / "line.h5"
    tab = make_sweep(p, ["controller.feedback.scale"], [list(np.linspace(-0.9, -0.1, 9))])
    tab["iterations_to_tol"] = -1
    with h5py.File(p, "a") as f:
        f["table"][...] = tab
    fig = plot_sweep_line(load_sweep(p), "controller.feedback.scale", metric="iterations_to_tol")
    ax = fig.axes[0]
    assert "no point reached tolerance" in [t.get_text() for t in ax.texts] and list(ax.get_yticks()) == []
    assert tick_label_overlaps(fig) == [] and legends_outside_figure(fig) == []

# ---------------------------------------------------------------------------------------------- (3) comparison legends


def _named(run, names):
    return [dataclasses.replace(run, name=n) for n in names]


@pytest.mark.parametrize("names", [["compare_paper_law", "compare_constrained", "compare_model_free"],
                                   ["a", "b"], ["paper_law_with_a_long_name_here", "b", "c", "d"]])
def test_comparison_legends_stay_inside_the_figure(short_run, names):
    runs = _named(load_run(short_run), names)
    specs = {s.key: s for s in COMPARE_FIGURES}
    for key in ("compare_rms", "compare_tracking", "compare_input"):
        fig = specs[key].figure(runs, run_labels(runs))
        assert fig.legends and legends_outside_figure(fig) == [], (key, names)


# ---------------------------------------------------------------------------------------------- (1) eigenvalues


def test_eigenvalue_ticks_apart_and_fast_poles_whole(wide_run, run_file_linear):
    """Five decades of real parts (-3140 .. 0.002) and a 3140i pair: a symmetric-log plot whose tick labels do not
    touch and whose extreme poles are drawn whole; the linear case (every magnitude within 2.5 decades) too."""
    for run in (wide_run, run_file_linear):
        fig = FIGURES["e_eigenvalues"].figure(run)
        assert tick_label_overlaps(fig) == [] and clipped_markers(fig) == [], run.path.name
        assert legend_overlaps(fig) == [] and legends_outside_figure(fig) == []
    ax = FIGURES["e_eigenvalues"].figure(wide_run).axes[0]
    assert ax.get_xscale() == "symlog" and ax.get_yscale() == "symlog"
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert "0" in labels and len(labels) >= 3


@pytest.fixture
def run_file_linear(short_run, tmp_path):
    p = tmp_path / "linear.h5"
    shutil.copyfile(short_run, p)
    write_stability(p)
    return load_run(p)


# ---------------------------------------------------------------------------------------------- (2) comparison poles


def test_comparison_stability_spreads_the_slow_eigenvalues(wide_run, run_file_linear):
    """A fast mode at 3140i must not flatten the other eigenvalues onto zero: the slow ones (|lambda| < 100) of
    both runs cover more than a quarter of the eigenvalue axes in both directions, and the note says why."""
    from ilcrun.report.style import Context

    runs = [dataclasses.replace(run_file_linear, name="slow"), dataclasses.replace(wide_run, name="fast_mode")]
    spec = {s.key: s for s in COMPARE_FIGURES}["compare_stability"]
    ctx = Context()
    fig = spec.figure(runs, run_labels(runs), ctx)
    ax = fig.axes[0]
    fig.canvas.draw()
    slow = np.concatenate([ax.transData.transform(np.asarray(ln.get_xydata(), float)) for ln in ax.lines
                           if ln.get_marker() in ("o", "x")])
    slow_values = np.concatenate([np.asarray(ln.get_xydata(), float) for ln in ax.lines
                                  if ln.get_marker() in ("o", "x")])
    slow = slow[np.hypot(*slow_values.T) < 100]
    bb = ax.get_window_extent()
    assert np.ptp(slow[:, 0]) > 0.25 * bb.width and np.ptp(slow[:, 1]) > 0.25 * bb.height
    assert tick_label_overlaps(fig) == [] and clipped_markers(fig) == [] and legends_outside_figure(fig) == []
    assert any("symmetric-log" in n and "3140i" in n for n in ctx.notes)
