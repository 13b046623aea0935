"""ilcrun report: every figure is produced, the data drawn is the data in the file, skipped figures
are reported with reasons, and the CLI end to end. Run files come from real short experiments; the
/stability group and the sweep files are written here with h5py following the documented layout."""

from __future__ import annotations

import itertools
import json
import shutil

import h5py
import numpy as np
import pytest
import yaml
from conftest import short_raw
from matplotlib.colors import LogNorm
from matplotlib.patches import Rectangle
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.report import (
    ReportError,
    SkipFigure,
    load_run,
    load_sweep,
    make_report,
    plot_eigenvalues,
    plot_input,
    plot_joints,
    plot_rms,
    plot_stiffness,
    plot_sweep_heatmap,
    plot_sweep_line,
    plot_tracking,
)

runner = CliRunner()
RUN_KEYS = ["a_rms", "b_tracking", "c_joints", "d_input", "e_eigenvalues", "f_stiffness"]

EIG_OPEN = np.array([-2.33 + 2.88j, -2.33 - 2.88j, -12.02, 2.5])
EIG_CLOSED = np.array([-1.98, -72.19, -5.75 + 2.67j, -5.75 - 2.67j])
EIG_LIN = np.array([-2.0, -70.0, -5.7 + 2.6j, -5.7 - 2.6j])
K_OPEN = np.array([[1.2, 0.3], [0.3, 0.8]])
K_CLOSED = np.array([[1.9, 0.6], [0.3, 0.8]])


def _run(tmp, name, **changes):
    cfg = tmp / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(short_raw(**changes), sort_keys=False))
    out = tmp / f"{name}.h5"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    return out


def write_stability(path, drop=()):
    """Replace /stability by a known group (the layout of the brief); ``drop`` leaves datasets out."""
    data = dict(q_eq=[2.72, -1.14], u_eq=[4.76], residual=1e-12, eig_open=EIG_OPEN, eig_closed=EIG_CLOSED,
                eig_closed_linear_counterpart=EIG_LIN, n_unstable=1, stabilizable=True, K_open=K_OPEN, K_closed=K_CLOSED,
                stiffness_distance=np.linalg.norm(K_OPEN - K_CLOSED, 2), kappa=2.0, stiffness_ok=True)
    with h5py.File(path, "a") as f:
        if "stability" in f:
            del f["stability"]
        g = f.create_group("stability")
        for k, v in data.items():
            if k not in drop:
                g.create_dataset(k, data=np.asarray(v))


def drop_stability(path):
    with h5py.File(path, "a") as f:
        if "stability" in f:
            del f["stability"]


@pytest.fixture(scope="module")
def files(tmp_path_factory, short_run):
    tmp = tmp_path_factory.mktemp("report")
    base = short_run  # a complete short run (the session's; copied before any edit)
    diverged = _run(tmp, "diverged", **{"controller.feedback.scale": 1.0, "divergence.q_max": 1.4, "safety.enabled": False})  # the literal law: diverges in trial 0
    return tmp, base, diverged


@pytest.fixture
def run_file(files, tmp_path):
    """A complete run file with a known /stability group."""
    p = tmp_path / "run.h5"
    shutil.copy(files[1], p)
    write_stability(p)
    return p


@pytest.fixture(scope="module")
def full_report(files):
    """The report of a complete run file with a known /stability group, its figures kept: written once and read by
    the tests of the report's files, index and figure sizes (each report draws every figure, seconds of work)."""
    tmp = files[0]
    p = tmp / "run_full.h5"
    shutil.copy(files[1], p)
    write_stability(p)
    return p, make_report(p, tmp / "rep_full", keep_figures=True)


def _ax_line(ax, label):
    lines = [ln for ln in ax.lines if ln.get_label() == label]
    assert len(lines) == 1, [ln.get_label() for ln in ax.lines]
    return lines[0]


def _vlines_x(ax):
    """x of the vertical lines (axvline) of an axes."""
    out = []
    for ln in ax.lines:
        x = np.asarray(ln.get_xdata(), float)
        if x.size == 2 and x[0] == x[1] and list(ln.get_ydata()) == [0, 1]:
            out.append(float(x[0]))
    return out


# ---------------------------------------------------------------------------------------------- run files


def test_run_report_every_figure_and_index(full_report):
    run_file, res = full_report
    assert list(res.figures) == RUN_KEYS and not res.skipped
    for p in res.files:
        assert p.exists() and p.stat().st_size > 1000 if p.suffix == ".png" else p.exists()
    md = res.index.read_text()
    for key in RUN_KEYS:
        assert f"](fig_{key}.png)" in md
    with h5py.File(run_file) as f:
        name = f.attrs["name"]
    assert md.startswith(f"# ilcrun report: {name}")
    assert "Skipped" not in md
    # numeric tables: the RMS of every iteration and the eigenvalues are in the index
    with h5py.File(run_file) as f:
        rms = f["summary/rms"][()]
    for v in rms:
        assert f"{v:.4g}" in md
    assert "-72.19 + 0i" in md and "| K_open" not in md and "`K_closed` [N m/rad]" in md


def test_plotted_data_equals_file(run_file):
    run = load_run(run_file)
    with h5py.File(run_file) as f:
        rms = f["summary/rms"][()]
        ev_rms = f["summary"].attrs["evaluation_rms"]
        y_d = f["reference/y_d"][:, 0, 0]
        t = f["reference/t"][()]
        last = sorted(f["iterations"].keys())[-1]
        y_last = f[f"iterations/{last}/y"][:, 0, 0]
        y_ev = f["evaluation/y"][:, 0, 0]
        q_last = f[f"iterations/{last}/q"][()]
        q_ev = f["evaluation/q"][()]
        us = [f[f"iterations/{k}/u"][:, 0] for k in sorted(f["iterations"].keys())]
        u_ff, u_fb = f[f"iterations/{last}/u_ff"][:, 0], f[f"iterations/{last}/u_fb"][:, 0]
        t_dist = json.loads(f["evaluation"].attrs["disturbances"])[0][0]
        name = f.attrs["name"]
    j = int(last)

    fig_a = plot_rms(run)
    ax = fig_a.axes[0]
    np.testing.assert_array_equal(_ax_line(ax, "learning trial").get_ydata(), rms)
    np.testing.assert_array_equal(_ax_line(ax, "learning trial").get_xdata(), np.arange(len(rms)))
    assert _ax_line(fig_a.axes[1], "evaluation rollout").get_ydata()[0] == ev_rms  # apart from the learning curve
    assert ax.get_yscale() == "log" and "[rad]" in ax.get_ylabel() and ax.get_title().startswith(f"{name}: ")

    fig_b = plot_tracking(run)
    ax = fig_b.axes[0]
    np.testing.assert_array_equal(_ax_line(ax, "$y_d$ (reference)").get_ydata(), y_d)
    np.testing.assert_array_equal(_ax_line(ax, "$y_d$ (reference)").get_xdata(), t)
    np.testing.assert_array_equal(_ax_line(ax, f"$y$, trial j = {j}").get_ydata(), y_last)
    np.testing.assert_array_equal(_ax_line(ax, "$y$, evaluation").get_ydata(), y_ev)
    assert _ax_line(ax, "disturbance").get_xdata()[0] == t_dist == 1.5
    assert r"q_\mathrm{shoulder} + q_\mathrm{elbow}" in ax.get_ylabel() and ax.get_legend() is not None
    axe = fig_b.axes[1]  # the tracking error of the last trial
    np.testing.assert_allclose(_ax_line(axe, f"$y_d - y$, trial j = {j}").get_ydata(), y_d - y_last)
    assert "[s]" in axe.get_xlabel() and "[rad]" in axe.get_ylabel()

    fig = plot_joints(run)
    top, bottom = fig.axes[:2]
    for axj, q in ((top, q_last), (bottom, q_ev)):
        sh, el = _ax_line(axj, "shoulder (actuated)"), _ax_line(axj, "elbow (passive)")
        np.testing.assert_array_equal(sh.get_ydata(), q[:, 0])
        np.testing.assert_array_equal(el.get_ydata(), q[:, 1])
        assert sh.get_linestyle() == "-" and el.get_linestyle() == "--"
        assert axj.get_ylabel() == "joint angle [rad]"

    fig = plot_input(run)
    top, bottom, fb_axis = [a for a in fig.axes if a.get_label() != "<colorbar>"][:3]
    ramp = [ln for ln in top.lines if not _is_vline(ln)]
    assert len(ramp) == len(us)
    for ln, u in zip(ramp, us):
        np.testing.assert_array_equal(ln.get_ydata(), u)
    colours = [ln.get_color() for ln in ramp]
    assert len(set(map(tuple, colours))) == len(us)  # a colour per iteration
    np.testing.assert_array_equal(_ax_line(bottom, "$u_{ff}$ (feedforward)").get_ydata(), u_ff)
    np.testing.assert_array_equal(_ax_line(fb_axis, "$u_{fb}$ (feedback)").get_ydata(), u_fb)  # on its own axis
    np.testing.assert_allclose(_ax_line(bottom, "$u$ = $u_{ff}$ + $u_{fb}$").get_ydata(), u_ff + u_fb)
    assert "[N m]" in top.get_ylabel() and "[N m]" in bottom.get_ylabel()

    ax = plot_eigenvalues(run).axes[0]
    for label, ev in (("open loop", EIG_OPEN), ("closed loop, law (4)", EIG_CLOSED), ("closed loop, linear counterpart", EIG_LIN)):
        ln = _ax_line(ax, label)
        np.testing.assert_array_equal(ln.get_xdata(), ev.real)
        np.testing.assert_array_equal(ln.get_ydata(), ev.imag)
    assert 0.0 in _vlines_x(ax)  # the imaginary axis: stability boundary
    assert "[1/s]" in ax.get_xlabel() and "[1/s]" in ax.get_ylabel()
    assert "open loop 1 unstable, stabilizable; closed stable" in ax.get_title()

    fig = plot_stiffness(run)
    axk, axd = fig.axes
    bars = [p for p in axk.patches if isinstance(p, Rectangle)]
    heights = sorted(round(b.get_height(), 12) for b in bars)
    assert heights == sorted(np.round(np.concatenate([K_OPEN.ravel(), K_CLOSED.ravel()]), 12))
    (bar,) = [p for p in axd.patches if isinstance(p, Rectangle)]
    assert bar.get_width() == pytest.approx(np.linalg.norm(K_OPEN - K_CLOSED, 2))
    assert 2.0 in _vlines_x(axd)
    assert "within the bound" in axd.get_title() and "[N m/rad]" in axk.get_ylabel()


def _is_vline(ln):
    x = np.asarray(ln.get_xdata(), float)
    return x.size == 2 and x[0] == x[1] and list(ln.get_ydata()) == [0, 1]


def test_figures_fit_a_column_and_fonts_at_least_8pt(full_report):
    _, res = full_report
    for key, fig in res.objects.items():
        assert fig.get_size_inches()[0] == pytest.approx(3.5), key
        for text in fig.findobj(lambda a: hasattr(a, "get_fontsize") and hasattr(a, "get_text")):
            if text.get_text():
                assert text.get_fontsize() >= 8, (key, text.get_text(), text.get_fontsize())


def test_without_stability_every_other_figure_and_reasons(files, tmp_path):
    p = tmp_path / "nostab.h5"
    shutil.copy(files[1], p)
    drop_stability(p)
    res = make_report(p, tmp_path / "rep")
    assert list(res.figures) == RUN_KEYS[:4]
    assert set(res.skipped) == {"e_eigenvalues", "f_stiffness"}
    assert all("no /stability group" in why for why in res.skipped.values())
    md = res.index.read_text()
    assert "## Skipped figures" in md and "`e_eigenvalues`: no /stability group" in md
    assert not (tmp_path / "rep" / "fig_e_eigenvalues.png").exists()


@pytest.mark.slow  # two reports
def test_partial_stability_group(files, tmp_path):
    p = tmp_path / "partial.h5"
    shutil.copy(files[1], p)
    write_stability(p, drop=("eig_closed_linear_counterpart", "K_open", "K_closed", "kappa"))
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    assert "e_eigenvalues" in res.figures and "f_stiffness" in res.figures
    assert any("eig_closed_linear_counterpart" in n for n in res.notes)
    assert any("only the distance" in n for n in res.notes)
    # kappa falls back to controller.kappa of /config_resolved (2.0 in the config)
    axd = res.objects["f_stiffness"].axes[0]
    assert 2.0 in _vlines_x(axd)
    write_stability(p, drop=("eig_open", "eig_closed", "eig_closed_linear_counterpart", "K_open", "K_closed", "stiffness_distance"))
    res = make_report(p, tmp_path / "rep2")
    assert "eig_open" in res.skipped["e_eigenvalues"] and "K_open" in res.skipped["f_stiffness"]


def test_diverged_first_trial(files, tmp_path):
    """The literal law diverges in trial 0: no finite RMS, but tracking, joints and input are drawn up to the divergence."""
    p = files[2]
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    with h5py.File(p) as f:
        assert f.attrs["status"] == "diverged"
        g = f["iterations/0000"]
        t_div, y = g.attrs["diverged_at"], g["y"][:, 0, 0]
    assert {"b_tracking", "c_joints", "d_input"} <= set(res.figures)
    assert "every trial diverged" in res.skipped["a_rms"]
    ax = res.objects["b_tracking"].axes[0]
    np.testing.assert_array_equal(_ax_line(ax, "$y$, trial j = 0").get_ydata(), y)  # NaN after the divergence, as in the file
    assert _ax_line(ax, "divergence").get_xdata()[0] == pytest.approx(t_div)
    assert "`a_rms`: no finite RMS value" in res.index.read_text()


@pytest.mark.slow  # a report of four figures
def test_diverged_later_trial_and_incomplete_file(files, tmp_path):
    """A run that diverges in its last trial (NaN after the divergence) and has no /summary or /evaluation."""
    p = tmp_path / "cut.h5"
    shutil.copy(files[1], p)
    drop_stability(p)
    with h5py.File(p, "a") as f:
        del f["summary"], f["evaluation"]
        f.attrs["status"] = "incomplete"
        g = f["iterations/0002"]
        k = 100
        for key in ("q", "dq", "u", "u_ff", "u_fb", "y"):
            a = g[key][()]
            a[k:] = np.nan
            g[key][...] = a
        g.attrs["diverged"], g.attrs["diverged_at"], g.attrs["rms"] = True, g["t"][k], np.nan
        rms = [f[f"iterations/{j}"].attrs["rms"] for j in sorted(f["iterations"].keys())]
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    assert list(res.figures) == RUN_KEYS[:4]
    ax = res.objects["a_rms"].axes[0]
    np.testing.assert_array_equal(_ax_line(ax, "learning trial").get_ydata(), rms)  # from the per-iteration attrs
    assert _ax_line(ax, "diverged trial").get_xdata()[0] == 2
    assert "attribute rms of /iterations/<j>" in res.index.read_text()
    axb = res.objects["b_tracking"].axes[0]
    assert [ln.get_label() for ln in axb.lines if ln.get_label().startswith("$y$")] == ["$y$, trial j = 2"]


def test_file_with_header_only(files, tmp_path):
    p = tmp_path / "empty.h5"
    shutil.copy(files[1], p)
    with h5py.File(p, "a") as f:  # a run stopped before its first trial (a complete one without trials is damaged)
        for g in ("iterations", "evaluation", "summary", "stability"):
            if g in f:
                del f[g]
        f.attrs["status"] = "incomplete"
    res = make_report(p, tmp_path / "rep")
    assert not res.figures and set(res.skipped) == set(RUN_KEYS)
    assert "no learning iteration" in res.skipped["a_rms"] and res.index.exists()


# ---------------------------------------------------------------------------------------------- sweep files


def make_sweep(path, axes, values, name="gain_sweep", kappa=2.0, seed=0):
    rng = np.random.default_rng(seed)
    pts = list(itertools.product(*values))
    dt = [(a, "f8") for a in axes] + [("status", "S10"), ("final_rms", "f8"), ("iterations_done", "i8"),
                                      ("iterations_to_tol", "i8"), ("stable", "?"), ("stiffness_distance", "f8"), ("wall_s", "f8")]
    rows = []
    for k, p in enumerate(pts):
        rms, st = float(10 ** rng.uniform(-3, 0)), b"complete"
        if k % 7 == 3:
            st, rms = b"diverged", np.nan
        if k % 11 == 5:
            st, rms = b"error", np.nan
        rows.append(tuple(p) + (st, rms, 10, int(rng.integers(1, 10)) if rms < 0.1 else -1, bool(k % 5 != 1),
                                float(rng.uniform(0, 4)), 0.3))
    tab = np.array(rows, dtype=dt)
    with h5py.File(path, "w") as f:
        f.attrs["kind"], f.attrs["name"] = "sweep", name
        ds = f.create_dataset("table", data=tab)
        ds.attrs["axes"] = json.dumps(axes)
        if kappa is not None:
            ds.attrs["kappa"] = kappa
    return tab


AX2 = ["controller.feedback.scale", "controller.epsilon"]


def test_sweep_two_axes_heatmaps(tmp_path):
    p = tmp_path / "sw.h5"
    xs, ys = [-1.0, -0.5, -0.25, 0.25], [0.3, 0.6, 0.9]
    tab = make_sweep(p, AX2, [xs, ys])
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    assert list(res.figures) == ["sweep_final_rms", "sweep_iterations_to_tol"] and not res.skipped
    ax = res.objects["sweep_final_rms"].axes[0]
    mesh = ax.collections[0]
    Z = np.ma.filled(mesh.get_array(), np.nan).reshape(len(ys), len(xs))
    for r in tab:
        i, j = ys.index(r["controller.epsilon"]), xs.index(r["controller.feedback.scale"])
        if r["status"] == b"complete":
            assert Z[i, j] == r["final_rms"]
        else:
            assert np.isnan(Z[i, j])
    assert isinstance(mesh.norm, LogNorm)
    hatched = [pt for pt in ax.patches if pt.get_hatch()]
    complete = tab["status"] == b"complete"
    n_unstable = int((~tab["stable"] & complete).sum())
    n_over = int(((tab["stiffness_distance"] > 2.0) & complete).sum())
    assert len([h for h in hatched if h.get_hatch() == "////"]) == n_unstable > 0
    assert len(hatched) - n_unstable == n_over > 0
    assert ax.get_xlabel() == r"$\Gamma_{fb}$" and "gain_sweep" in ax.get_title()
    it_ax = res.objects["sweep_iterations_to_tol"].axes[0]
    Zi = np.ma.filled(it_ax.collections[0].get_array(), np.nan).reshape(len(ys), len(xs))
    for r in tab:
        i, j = ys.index(r["controller.epsilon"]), xs.index(r["controller.feedback.scale"])
        want = r["iterations_to_tol"] if r["status"] == b"complete" and r["iterations_to_tol"] >= 0 else np.nan
        np.testing.assert_equal(Zi[i, j], want)
    # the sorted table of best points: feasible complete points first, by final RMS
    md = res.index.read_text()
    table = [ln for ln in md.splitlines() if ln.startswith("| 1 |") or ln.startswith("| 2 |")]
    ok = complete & tab["stable"] & (tab["stiffness_distance"] <= 2.0)
    best = tab[ok][np.argsort(tab[ok]["final_rms"])]
    assert f"| {best[0]['final_rms']:.4g} |" in table[0] and f"| {best[1]['final_rms']:.4g} |" in table[1]
    assert "kappa = 2 (attribute kappa of /table)" in md


def test_sweep_one_axis_lines(tmp_path):
    p = tmp_path / "sw1.h5"
    xs = list(np.linspace(-1, 1, 9))
    tab = make_sweep(p, ["controller.feedback.scale"], [xs], kappa=None)
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    assert list(res.figures) == ["sweep_final_rms", "sweep_iterations_to_tol"]
    ax = res.objects["sweep_final_rms"].axes[0]
    ok = tab["status"] == b"complete"
    ln = _ax_line(ax, "complete")
    np.testing.assert_array_equal(ln.get_xdata(), tab["controller.feedback.scale"][ok])
    np.testing.assert_array_equal(ln.get_ydata(), tab["final_rms"][ok])
    assert ax.get_yscale() == "log"
    assert sorted(_vlines_x(ax)) == sorted(tab["controller.feedback.scale"][~ok])  # failed points
    assert "kappa = 2 (default 2.0)" in res.index.read_text()


@pytest.mark.slow  # six figures; one and two axes are the fast slice
def test_sweep_three_axes_pairs_at_best_point(tmp_path):
    p = tmp_path / "sw3.h5"
    axes = AX2 + ["horizon"]
    tab = make_sweep(p, axes, [[-1.0, -0.5, 0.5], [0.3, 0.9], [2.0, 5.0, 10.0]])
    res = make_report(p, tmp_path / "rep", keep_figures=True)
    assert len(res.figures) == 6 and not res.skipped
    sw = load_sweep(p)
    best = tab[sw.best()]
    ax = res.objects["sweep_final_rms__controller.feedback.scale__horizon"].axes[0]
    assert f"$\\varepsilon$ = {best['controller.epsilon']:.4g}" in ax.get_title()
    assert ax.get_ylabel() == "$T$ [s]"
    Z = np.ma.filled(ax.collections[0].get_array(), np.nan).reshape(3, 3)
    sl = tab[(tab["controller.epsilon"] == best["controller.epsilon"]) & (tab["status"] == b"complete")]
    for r in sl:
        i, j = [2.0, 5.0, 10.0].index(r["horizon"]), [-1.0, -0.5, 0.5].index(r["controller.feedback.scale"])
        assert Z[i, j] == r["final_rms"]


def test_sweep_bad_table_is_skipped_with_reason(tmp_path):
    p = tmp_path / "bad.h5"
    make_sweep(p, AX2, [[1.0, 2.0], [0.3, 0.6]])
    with h5py.File(p, "a") as f:
        f["table"].attrs["axes"] = json.dumps(["controller.nope"])
    res = make_report(p, tmp_path / "rep")
    assert not res.figures and "controller.nope" in res.skipped["sweep"]
    with pytest.raises(SkipFigure):
        plot_sweep_heatmap(load_sweep(p), "controller.nope", "controller.epsilon")
    with pytest.raises(SkipFigure):
        plot_sweep_line(load_sweep(p), "controller.nope")


# ---------------------------------------------------------------------------------------------- CLI


@pytest.mark.slow  # three reports (png, pdf, sweep); the fast CLI report: test_hardening's names with markup
def test_cli_report_end_to_end(run_file, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "results" / run_file.stem
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    (out / "fig_z_old.png").write_bytes(b"old")
    r = runner.invoke(app, ["report", str(run_file)])
    assert r.exit_code == 0, r.output
    for key in RUN_KEYS:
        assert (out / f"fig_{key}.png").exists() and f"fig_{key}.png" in r.output
    assert (out / "index.md").exists() and "6 figures, 0 skipped" in r.output
    assert (out / "notes.txt").read_text() == "mine" and (out / "fig_z_old.png").read_bytes() == b"old"
    assert "fig_z_old.png" in (out / "index.md").read_text()  # named as left from an earlier report

    drop_stability(run_file)
    r = runner.invoke(app, ["report", str(run_file), "-o", str(tmp_path / "pdf"), "--format", "pdf"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "pdf").iterdir()) == sorted([f"fig_{k}.pdf" for k in RUN_KEYS[:4]] + ["index.md"])
    assert "skipped e_eigenvalues: no /stability group" in r.output
    assert (tmp_path / "pdf" / "fig_a_rms.pdf").read_bytes().startswith(b"%PDF")

    sw = tmp_path / "sweep.h5"
    make_sweep(sw, AX2, [[1.0, 2.0], [0.3, 0.6]])
    r = runner.invoke(app, ["report", str(sw), "-q"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "results" / "sweep" / "fig_sweep_final_rms.png").exists()


def test_cli_report_errors_one_line_exit_2(tmp_path, files):
    not_h5 = tmp_path / "x.h5"
    not_h5.write_text("hello")
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["a"] = 1
    other_kind = tmp_path / "other.h5"
    with h5py.File(other_kind, "w") as f:
        f.attrs["kind"] = "benchmark"
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    cases = [([str(tmp_path / "missing.h5")], "file not found"),
             ([str(not_h5)], "not a readable HDF5 file"),
             ([str(foreign)], "not an ilcrun result file"),
             ([str(other_kind)], "kind = 'benchmark'"),
             ([str(files[1]), "-o", str(a_file)], "exists and is not a directory")]
    for args, pattern in cases:
        r = runner.invoke(app, ["report"] + args)
        assert r.exit_code == 2, (args, r.output)
        assert pattern in r.output and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output
    with pytest.raises(ReportError):
        make_report(files[1], tmp_path / "o", fmt="svg")
    r = runner.invoke(app, ["report", "--help"])
    assert r.exit_code == 0 and "(a) RMS error" in r.output and "--format" in r.output


def test_two_reports_into_one_folder_do_not_mix(run_file, tmp_path):
    """Two `report -o DD` at once: the later replaced three of the earlier's figures (it took them for files that
    were there before it started) and the earlier still exited 0 with another run's figures. A report claims its
    folder (DD/.ilcrun-report.lock, its pid): a second one while the first's process lives is one line, exit 2,
    nothing written; a lock left by a killed report is taken over; a finished report leaves no lock."""
    import subprocess
    import sys

    out = tmp_path / "DD"
    out.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / ".ilcrun-report.lock").write_text(str(sleeper.pid))
        r = runner.invoke(app, ["report", str(run_file), "-o", str(out), "-q"])
        assert r.exit_code == 2, r.output
        assert (f"{out}: another ilcrun report (pid {sleeper.pid}) is writing this folder; wait for it to finish or "
                "choose another -o") in " ".join(r.output.split())
        assert not list(out.glob("fig_*")) and not (out / "index.md").exists()
    finally:
        sleeper.kill()
        sleeper.wait()
    r = runner.invoke(app, ["report", str(run_file), "-o", str(out), "-q"])   # the lock's process is gone
    assert r.exit_code == 0, r.output
    assert (out / "index.md").is_file() and not (out / ".ilcrun-report.lock").exists()
