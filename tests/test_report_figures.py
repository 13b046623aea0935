"""ilcrun report, the second round: comparison of several runs, legends never over data, the paper style and
--size, one-value sweep axes, the animation of the arm (frames, size, links equal to Pinocchio's forward
kinematics), finished trials counted in titles, and bad input as one line with exit code 2."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pinocchio as pin
import pytest
import yaml
from conftest import ROOT, short_raw
from legendcheck import has_legend, legend_overlaps
from matplotlib.figure import Figure
from PIL import Image
from test_report import AX2, make_sweep, write_stability
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.report import (
    COMPARE_FIGURES,
    ReportError,
    load_run,
    load_sweep,
    make_comparison,
    make_report,
    plot_sweep_heatmap,
    sweep_figures,
)
from ilcrun.report.compare import TOL
from ilcrun.report.run_figures import trials_text
from ilcrun.report.style import plural

runner = CliRunner()


def _run(tmp, name, urdf=None, **changes):
    raw = short_raw(**changes)
    raw["name"] = name
    if urdf is not None:
        raw["robot"]["urdf"] = str(urdf)
    cfg = tmp / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    out = tmp / f"{name}.h5"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cmp")
    return tmp, [_run(tmp, "paper_like"), _run(tmp, "softer_feedback", **{"controller.feedback.scale": -0.3}),
                 _run(tmp, "feedback_only", **{"controller.feedforward.enabled": False})]


def _png_size(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.format, im.size


# ---------------------------------------------------------------------------------------------- comparison


def test_comparison_of_three_runs(runs, tmp_path):
    tmp, files = runs
    res = make_comparison(files, tmp_path / "cmp", keep_figures=True)
    assert res.kind == "comparison" and list(res.figures) == [s.key for s in COMPARE_FIGURES] and not res.skipped
    for spec in COMPARE_FIGURES:
        fmt, size = _png_size(res.figures[spec.key])
        fig = res.objects[spec.key]
        w, h = fig.get_size_inches()
        assert fmt == "PNG" and size == (round(w * 150), round(h * 150)), (spec.key, size)
        assert w == pytest.approx(spec.width)
    names = ["paper_like", "softer_feedback", "feedback_only"]
    leg_text = [t.get_text() for leg in res.objects["compare_rms"].legends for t in leg.get_texts()]
    assert leg_text == [f"{k}. {n}" for k, n in enumerate(names, 1)]
    # the RMS lines are the files' /summary/rms
    ax = res.objects["compare_rms"].axes[0]
    md = res.index.read_text()
    rows = [ln for ln in md.splitlines() if re.match(r"^\| [123] \|", ln)]
    assert len(rows) == 3
    for k, (path, name, row) in enumerate(zip(files, names, rows)):
        with h5py.File(path) as f:
            rms = f["summary/rms"][()]
            ev = f["summary"].attrs["evaluation_rms"]
            dist = float(f["stability/stiffness_distance"][()])
            verdict = f["diagnostics"].attrs["verdict"]
        line = [ln for ln in ax.lines if ln.get_label() == f"{k + 1}. {name}"][0]
        np.testing.assert_array_equal(line.get_ydata(), rms)
        below = np.flatnonzero(rms <= TOL)
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1] == name and cells[2] == f"`{path.name}`" and cells[3] == "complete"
        assert cells[4] == f"{len(rms)} trials"
        assert cells[5] == f"{rms[-1]:.4g}" and cells[6] == f"{ev:.4g}"
        assert cells[7] == (str(below[0]) if below.size else "not reached")
        assert cells[8] == f"{dist:.4g}" and cells[10] == (verdict.decode() if isinstance(verdict, bytes) else verdict)
    assert "feedback_only" in rows[2] and "no learning" in rows[2]


def test_comparison_cli_and_bad_input_one_line_exit_2(runs, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tmp, files = runs
    r = runner.invoke(app, ["report", *map(str, files), "-q"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "results" / "compare_paper_like_softer_feedback_feedback_only"
    assert (out / "index.md").exists() and "4 figures, 0 skipped" in r.output
    sweep = tmp_path / "sw.h5"
    make_sweep(sweep, AX2, [[1.0, 2.0], [0.3, 0.6]])
    cases = [([str(files[0]), str(tmp_path / "missing.h5")], "missing.h5: file not found"),
             ([str(files[0]), str(sweep)], "sw.h5: a sweep file; a comparison takes run files only"),
             ([str(files[0]), str(files[0])], "given twice"),
             ([str(files[0]), "--size", "3.5"], "--size '3.5': must be WIDTH,HEIGHT in inches"),
             ([str(files[0]), "--size", "a,b"], "--size 'a,b': must be WIDTH,HEIGHT"),
             ([str(files[0]), "--size", "100,2"], "between 0.5 and 30 inches"),
             ([str(files[0]), str(files[1]), "--animate"], "--combined and --animate take one run file"),
             ([str(sweep), "--animate"], "a sweep file; --combined and --animate take a run file")]
    for args, pattern in cases:
        r = runner.invoke(app, ["report", *args, "-o", str(tmp_path / "bad")])
        assert r.exit_code == 2, (args, r.output)
        assert pattern in r.output and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output
    with pytest.raises(ReportError):
        make_comparison([files[0]], tmp_path / "one")


# ---------------------------------------------------------------------------------------------- legends


def test_legend_check_finds_a_legend_over_data():
    """The helper itself: a legend put on top of a line is reported, one moved off it is not."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=(3, 2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    x = np.linspace(0, 1, 50)
    ax.plot(x, np.ones_like(x), label="flat")
    ax.plot(x, x, label="ramp")
    ax.set_ylim(0, 2)
    ax.legend(loc="center")
    assert legend_overlaps(fig)
    ax.set_ylim(0, 6)
    ax.legend(loc="upper left")
    assert not legend_overlaps(fig)


@pytest.mark.slow  # five reports, one of each kind
def test_no_legend_over_data_in_any_figure(runs, tmp_path):
    tmp, files = runs
    p = tmp_path / "run.h5"
    p.write_bytes(files[0].read_bytes())
    write_stability(p)
    reports = [make_report(p, tmp_path / "a", keep_figures=True, combined=True),
               make_report(files[2], tmp_path / "b", keep_figures=True, style="paper"),
               make_comparison(files, tmp_path / "c", keep_figures=True)]
    sw = tmp_path / "sw.h5"
    make_sweep(sw, AX2, [[-1.0, -0.5, -0.25, 0.25], [0.3, 0.6, 0.9]])
    sw1 = tmp_path / "sw1.h5"
    make_sweep(sw1, ["controller.feedback.scale"], [list(np.linspace(-1, 1, 9))])
    reports += [make_report(sw, tmp_path / "d", keep_figures=True), make_report(sw1, tmp_path / "e", keep_figures=True)]
    checked = 0
    for res in reports:
        for key, fig in res.objects.items():
            if has_legend(fig):
                assert legend_overlaps(fig) == [], (res.name, key)
                checked += 1
    assert checked >= 16


# ---------------------------------------------------------------------------------------------- style and size


def _titles(fig):
    out = [ax.get_title() for ax in fig.axes if ax.get_title()]
    stack = [fig]
    while stack:
        f = stack.pop()
        text = f._suptitle.get_text() if f._suptitle is not None else ""
        if text and not re.fullmatch(r"\([a-d]\)", text):  # panel letters are not titles
            out.append(text)
        stack += list(f.subfigs)
    return out


@pytest.mark.slow  # three reports
def test_paper_style_has_no_titles_and_size_applies(runs, tmp_path):
    tmp, files = runs
    p = tmp_path / "run.h5"
    p.write_bytes(files[0].read_bytes())
    write_stability(p)
    default = make_report(p, tmp_path / "d", keep_figures=True)
    assert all(_titles(fig) for key, fig in default.objects.items()), "the default style names the experiment"
    res = make_report(p, tmp_path / "p", keep_figures=True, style="paper", size=(3.3, 4.2), combined=True)
    assert set(res.figures) == {"a_rms", "b_tracking", "c_joints", "d_input", "e_eigenvalues", "f_stiffness", "fig1"}
    for key, fig in res.objects.items():
        assert _titles(fig) == [], (key, _titles(fig))
        size = (7.16, 6.4) if key == "fig1" else (3.3, 4.2)  # --size is for the single figures
        assert tuple(fig.get_size_inches()) == pytest.approx(size), key
        fonts = {t.get_fontfamily()[0] for t in fig.findobj(lambda a: hasattr(a, "get_fontfamily")) if t.get_text()}
        assert fonts == {"serif"}, (key, fonts)
        assert _png_size(res.figures[key])[1] == (round(size[0] * 150), round(size[1] * 150))
    cmp = make_comparison(files, tmp_path / "c", keep_figures=True, style="paper")
    assert all(_titles(fig) == [] for fig in cmp.objects.values())


@pytest.mark.slow  # a combined report (fig1 is drawn by the paper-style test too)
def test_combined_fig1_has_four_lettered_panels(runs, tmp_path):
    tmp, files = runs
    res = make_report(files[0], tmp_path / "f", keep_figures=True, combined=True)
    fig = res.objects["fig1"]
    assert tuple(fig.get_size_inches()) == pytest.approx((7.16, 6.4))
    letters = [sf._suptitle.get_text() for sf in fig.subfigs[0].subfigs] if fig.subfigs and fig.subfigs[0].subfigs \
        else [sf._suptitle.get_text() for sf in fig.subfigs]
    assert letters == ["(a)", "(b)", "(c)", "(d)"]
    # the panels are the single figures' drawings: (a)'s learning curve is /summary/rms
    with h5py.File(files[0]) as f:
        rms = f["summary/rms"][()]
    line = [ln for ax in fig.axes for ln in ax.lines if ln.get_label() == "learning trial"][0]
    np.testing.assert_array_equal(line.get_ydata(), rms)


# ---------------------------------------------------------------------------------------------- sweeps


def test_one_value_sweep_axes_are_not_drawn(tmp_path):
    p = tmp_path / "pins.h5"
    axes = AX2 + ["controller.kappa", "horizon"]
    tab = make_sweep(p, axes, [[-1.0, -0.5, 0.5], [0.3, 0.9], [2.0], [10.0]])
    tab["status"][:2], tab["final_rms"][:2] = [b"complete", b"diverged"], [0.5, np.nan]
    tab["iterations_to_tol"][:2] = -1
    tab["stable"][:2] = True
    with h5py.File(p, "a") as f:  # one point that never reached the tolerance, one that failed
        f["table"][...] = tab
    sw = load_sweep(p)
    assert [s.key for s in sweep_figures(sw)] == ["sweep_final_rms", "sweep_iterations_to_tol"]
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    assert list(res.figures) == ["sweep_final_rms", "sweep_iterations_to_tol"]
    ax = res.objects["sweep_final_rms"].axes[0]
    Z = np.ma.filled(ax.collections[0].get_array(), np.nan)
    assert Z.size == 3 * 2  # a 2 x 3 heatmap over the varied axes, no 1 x N one over a pin
    assert ax.get_xlabel() == r"$\Gamma_{fb}$" and ax.get_ylabel() == r"$\varepsilon$"
    md = res.index.read_text()
    assert "`controller.feedback.scale` (Gamma_fb) x `controller.epsilon` (eps)" in md
    assert "fixed: `controller.kappa` = 2, `horizon` = 10" in md
    # the best point's star sits at its cell's centre
    best = tab[sw.best()]
    (star,) = [ln for ln in ax.lines if ln.get_marker() == "*"]
    assert (star.get_xdata()[0], star.get_ydata()[0]) == ([-1.0, -0.5, 0.5].index(best[AX2[0]]),
                                                         [0.3, 0.9].index(best[AX2[1]]))
    # log colour bar: at least three readable tick labels, no repeated ones
    cbar = res.objects["sweep_final_rms"].axes[1]
    labels = [t.get_text() for t in cbar.get_yticklabels() if t.get_text()]
    assert len(labels) >= 3 and len(set(labels)) == len(labels)
    # "failed" and "tolerance not reached" have distinct swatches
    leg = res.objects["sweep_iterations_to_tol"].legends[0]
    faces = {t.get_text(): tuple(h.get_facecolor()) for t, h in zip(leg.get_texts(), leg.legend_handles)
             if hasattr(h, "get_facecolor")}
    assert faces["failed (div., err.)"] != faces["n.r.: tolerance not reached"]
    # all axes pinned: skipped with the reason
    q = tmp_path / "one.h5"
    make_sweep(q, ["controller.kappa"], [[2.0]])
    res = make_report(q, tmp_path / "rep1")
    assert not res.figures and "every axis of the sweep has one value" in res.skipped["sweep"]


def test_heat_map_cell_labels_of_a_wide_grid_do_not_run_into_each_other(tmp_path):
    """Ten columns of failed points across a one-column figure (the shipped gain sweep's shape): the cell labels are
    drawn smaller or left out so that no two overlap ("err. err.uns." ran together), the legend lists every label
    present ("uns." was missing) and the report's index spells them out."""
    p = tmp_path / "wide.h5"
    scales = list(np.linspace(-0.9, 0.0, 10))
    tab = make_sweep(p, AX2, [scales, [0.2, 0.5, 0.9]])
    kinds = [b"error", b"unsafe", b"diverged"]
    tab["status"][:] = [kinds[i % 3] for i in range(len(tab))]
    tab["final_rms"][:] = np.nan
    with h5py.File(p, "a") as f:
        f["table"][...] = tab
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    fig = res.objects["sweep_final_rms"]
    fig.canvas.draw()
    ax = fig.axes[0]
    boxes = [t.get_window_extent() for t in ax.texts if t.get_text() in ("div.", "err.", "uns.")]
    assert all(not a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    legend = " ".join(t.get_text() for lg in fig.legends for t in lg.get_texts())
    assert "failed (div., err., uns.)" in legend, legend
    assert "uns. left the safety envelope" in res.index.read_text()


def test_sweep_table_text_as_str_or_bytes(tmp_path):
    """Text columns of /table stored as UTF-8 strings (variable length) read like fixed-length bytes."""
    p = tmp_path / "b.h5"
    tab = make_sweep(p, AX2, [[-1.0, -0.5], [0.3, 0.9]])
    q = tmp_path / "s.h5"
    dt = [(n, h5py.string_dtype() if n == "status" else tab.dtype[n]) for n in tab.dtype.names]
    new = np.array([tuple(r[n].decode() if n == "status" else r[n] for n in tab.dtype.names) for r in tab],
                   dtype=[(n, object if n == "status" else tab.dtype[n]) for n in tab.dtype.names])
    with h5py.File(q, "w") as f:
        f.attrs["kind"], f.attrs["name"] = "sweep", "gain_sweep"
        ds = f.create_dataset("table", data=new.astype(np.dtype(dt)))
        ds.attrs["axes"] = json.dumps(AX2)
        ds.attrs["kappa"] = 2.0
    a, b = load_sweep(p), load_sweep(q)
    assert list(a.status()) == list(b.status()) and a.best() == b.best()
    za = plot_sweep_heatmap(a, *AX2).axes[0].collections[0].get_array()
    zb = plot_sweep_heatmap(b, *AX2).axes[0].collections[0].get_array()
    np.testing.assert_array_equal(np.ma.filled(za, np.nan), np.ma.filled(zb, np.nan))


# ---------------------------------------------------------------------------------------------- counts


@pytest.mark.slow  # two reports and a run
def test_titles_count_finished_trials(runs, tmp_path):
    assert plural(0, "trial") == "0 trials" and plural(1, "trial") == "1 trial" and plural(3, "trial") == "3 trials"
    tmp, files = runs
    run = load_run(files[0])
    assert trials_text(run) == "3 trials"
    fig = make_report(files[0], tmp_path / "a", keep_figures=True).objects["a_rms"]
    assert fig.axes[0].get_title().endswith("(a) RMS tracking error, 3 trials")
    div = _run(tmp_path, "diverges", **{"controller.feedback.scale": 1.0, "divergence.q_max": 1.4, "safety.enabled": False})
    run = load_run(div)
    assert len(run.iterations) == 1 and not run.finished
    assert trials_text(run) == "0 of 1 trial finished"
    res = make_report(div, tmp_path / "d")
    assert "| learning trials in the file | 1 (0 finished) |" in res.index.read_text()


# ---------------------------------------------------------------------------------------------- animation


def _fk_points(urdf_text, q):
    """Joint origins and the tip, independently of the report: Pinocchio's forward kinematics."""
    model = pin.buildModelFromXML(urdf_text)
    data = model.createData()
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    tip = data.oMf[model.getFrameId("tip")].translation
    return np.array([data.oMi[1].translation, data.oMi[2].translation, tip])


@pytest.mark.parametrize("axis", ["y", pytest.param("x", marks=pytest.mark.slow)])  # the fast slice: y
def test_animation_frames_size_and_forward_kinematics(axis, tmp_path):
    urdf = None
    if axis == "x":  # the same arm turning about +x: its plane of motion is y-z, not x-z
        text = (ROOT / "robots" / "two_link.urdf").read_text().replace('<axis xyz="0 1 0"/>', '<axis xyz="1 0 0"/>')
        urdf = tmp_path / "two_link_x.urdf"
        urdf.write_text(text)
    path = _run(tmp_path, f"anim_{axis}", urdf=urdf, **{"evaluation": True})
    res = make_report(path, tmp_path / "rep", keep_figures=True, animate=True)
    gif = res.figures["arm"]
    assert gif.name == "fig_arm.gif" and gif.stat().st_size < 3e6
    anim = res.animation
    with h5py.File(path) as f:
        n = f["reference/t"].shape[0]
        dt = float(f["reference/t"][1] - f["reference/t"][0])
        urdf_text = f["model/urdf"][()].decode() if isinstance(f["model/urdf"][()], bytes) else f["model/urdf"][()]
        last = sorted(f["iterations"].keys())[-1]
        q_last, q_ev = f[f"iterations/{last}/q"][()], f["evaluation/q"][()]
    stride = round(1 / (25 * dt))
    assert len(anim.frames) == len(range(0, n, stride))
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == len(anim.frames) and im.info["duration"] == 40
        assert im.size == tuple(round(v * 90) for v in anim.fig.get_size_inches())
    # the plane: perpendicular to the joint axis
    world_axis = np.array([0.0, 1.0, 0.0]) if axis == "y" else np.array([1.0, 0.0, 0.0])
    assert abs(abs(anim.plane.normal @ world_axis) - 1) < 1e-9 and anim.plane.e2 @ np.array([0, 0, 1.0]) > 0.999
    for k in (0, len(anim.frames) // 3, len(anim.frames) - 1):
        anim.set_frame(k)
        i = anim.frames[k]
        for line, q in zip(anim.links, (q_last, q_ev)):
            want = _fk_points(urdf_text, q[i]) - anim.plane.origin
            want2 = np.stack([want @ anim.plane.e1, want @ anim.plane.e2], axis=1)
            np.testing.assert_allclose(np.column_stack(line.get_data()), want2, atol=1e-12)
    # the reference orientation: at the end of the last trial the dashed link is the tip link turned by y_d - y
    assert anim.ref_row == 0 and all(r is not None for r in anim.refs)
