"""Figures and a Markdown index for result files (``ilcrun report``).

Everything is read from the HDF5 files alone (titles from the root attr ``name``, joint names and actuated joints
from ``/model``, the law from ``/law``); nothing is read from a config on disk. The package, one concept a module:

* :mod:`.data`: all reading of result files (``load_run``, ``load_sweep``), schema 1 and 2;
* :mod:`.style`: sizes, fonts, the ``default`` and ``paper`` styles, titles, legends placed where no data is;
* :mod:`.run_figures`: the run figures (a)-(f) and the combined Fig. 1 (a)-(d), each with its table, in one list
  of figure specs (``RUN_FIGURES``);
* :mod:`.sweep_figures`: heatmaps and line plots over the varied axes of a sweep, and the table of its best points;
* :mod:`.compare`: the comparison of several run files, figures and table;
* :mod:`.animate`: the GIF of the arm moving, drawn from Pinocchio's forward kinematics;
* :mod:`.index`: Markdown tables and the writing of ``index.md``;
* :mod:`.driver`: what to draw for a file, drawing it, placing the files without clobbering anything.

A figure that cannot be drawn (missing group, every trial diverged, ...) is *skipped with a reason*; the reasons
are returned in :class:`ReportResult` and written into ``index.md``. Every figure is a
:class:`matplotlib.figure.Figure` on an Agg canvas (no pyplot, no GUI) so that tests can inspect the artists.
"""

from ilcrun.report.animate import ArmAnimation, make_animation
from ilcrun.report.compare import COMPARE_FIGURES, compare_table
from ilcrun.report.driver import ReportResult, default_out_dir, make_comparison, make_report
from ilcrun.report.run_figures import (
    FIG1,
    RUN_FIGURES,
    RunFigure,
    plot_eigenvalues,
    plot_fig1,
    plot_input,
    plot_joints,
    plot_rms,
    plot_stiffness,
    plot_tracking,
)
from ilcrun.report.style import FORMATS, STYLES, Context, SkipFigure, Style
from ilcrun.report.sweep_figures import axis_label, plot_sweep_heatmap, plot_sweep_line, sweep_figures, symbol
from ilcrun.results.views import ReportError, RolloutData, RunData, SweepData, load_run, load_sweep

__all__ = ["ArmAnimation", "COMPARE_FIGURES", "Context", "FIG1", "FORMATS", "RUN_FIGURES", "ReportError",
           "ReportResult", "RolloutData", "RunData", "RunFigure", "STYLES", "SkipFigure", "Style", "SweepData",
           "axis_label", "compare_table", "default_out_dir", "load_run", "load_sweep", "make_animation",
           "make_comparison", "make_report", "plot_eigenvalues", "plot_fig1", "plot_input", "plot_joints",
           "plot_rms", "plot_stiffness", "plot_sweep_heatmap", "plot_sweep_line", "plot_tracking", "sweep_figures",
           "symbol"]
