"""The names of the result files' groups, datasets, attributes and dimensions, in one place (schema version 3).

A run file (root attr ``kind = run``) and a sweep file (``kind = sweep``) are laid out as the README's "HDF5 result
layout" says; the writers (:mod:`ilcrun.results.run_writer`, :mod:`ilcrun.results.sweep_writer`) and the readers
(:mod:`ilcrun.results.readers`) take every name from here.

Schema 3 makes a file explain itself: every array dataset carries the attributes ``units`` and ``description``
(:data:`DATASETS`), and every axis of every array is an HDF5 dimension scale named after one of :data:`DIMS`. The
coordinate datasets (the scales) are at the root of a run file and in each ``/points/<id>`` group of a sweep file,
each named like its dimension (``time`` holds t, ``joint`` the joint names, ``input`` the actuated joints'
names, ``output`` the output names, ``derivative`` the orders 0 .. r, ``trial`` the trial indices j), so that
``xarray.open_datatree(path, engine="h5netcdf")`` shows named dimensions with coordinates (a netCDF reader names a
dimension after its scale dataset). t is stored once more as ``/reference/t`` and hard-linked (the same dataset, no
copy) as ``t`` into every trial group.
"""

from __future__ import annotations

from ilcrun.results.rollout import ROLLOUT_KEYS as ROLLOUT_KEYS
from ilcrun.results.rollout import ROLLOUT_OPTIONAL as ROLLOUT_OPTIONAL

# ------------------------------------------------------------------------------------------- kinds, root attributes
#: HDF5 file-format bounds of a result file: the 1.8 format (HDF5 >= 1.8 reads it) stores an attribute larger than
#: 64 KB densely; the earliest format cannot, and the list of datasets attached to the /time dimension scale (about
#: 10 per trial) outgrew it past ~400 trials (H5DSattach_scale failed when the finished run was assembled)
LIBVER = ("v108", "latest")

KIND_RUN = "run"
KIND_SWEEP = "sweep"
#: schema versions the readers accept (1: first layout; 2: certificate on the trial's grid; 3: self-describing)
READABLE_SCHEMAS = (1, 2, 3)
ATTR_KIND = "kind"
ATTR_SCHEMA = "schema_version"
ATTR_STATUS = "status"
ATTR_MESSAGE = "message"
ATTR_NAME = "name"
ATTR_CONTINUED_FROM = "continued_from"   # a run extended by ``ilcrun continue``: the file it continued
ATTR_RERUN_OF = "rerun_of"
#: JSON of what bitwise identity of a rerun depends on (run and sweep files written since issue 25; older files lack
#: it: environment unknown); the keys, in the writer's order:
ATTR_ENVIRONMENT = "environment"
ENVIRONMENT_KEYS = ("ilcrun", "numpy", "scipy", "pinocchio", "casadi", "blas", "lapack", "cpu", "cpu_features",
                    "machine", "os", "python")
STATUS_COMPLETE, STATUS_DIVERGED, STATUS_INCOMPLETE = "complete", "diverged", "incomplete"

# ------------------------------------------------------------------------------------------- groups and datasets
CONFIG = "config"                    # the YAML text as given
CONFIG_RESOLVED = "config_resolved"  # JSON of the validated config
MODEL = "model"
CONTROLLER_MODEL = "controller_model"
LAW = "law"
REFERENCE = "reference"
ITERATIONS = "iterations"
EVALUATION = "evaluation"
SUMMARY = "summary"
STABILITY = "stability"
DIAGNOSTICS = "diagnostics"
#: /diagnostics attribute: the certificate's method version (absent = 1; 2: the fixed point, the whole transient curve,
#: every rule, the stiffness along the path, issue 23); a rerun by a newer version recomputes the analysis
ATTR_CERTIFICATE_VERSION = "certificate_version"
CERTIFICATE_VERSION = 2
DIAGNOSIS = "diagnosis"              # the diagnosis along the path (ilcrun.analysis.diagnosis), before any trial
POINTS = "points"                    # sweep: one group per finished point
TABLE = "table"                      # sweep: one row per finished point
SWEEP_TEXT = "sweep"                 # sweep: the sweep YAML text

#: ROLLOUT_KEYS (the arrays of one rollout, always present) and ROLLOUT_OPTIONAL (present only with model error,
#: D_plant, or measurement noise, noise) are defined beside the rollout's data type, ilcrun.results.rollout
#: attributes of a rollout group
ROLLOUT_ATTRS = ("rms", "diverged", "diverged_at", "reason", "disturbances")
#: optional attribute of a rollout group: the det D(x) sign changes [[k, t_k], ...] (JSON) of a trial whose law uses
#: no D^-1 (ilcrun.law.feedback.law_uses_D_inverse), written only when there is one
ROLLOUT_D_CROSSINGS = "d_crossings"
#: attribute of a rollout group that stopped at the safety envelope: JSON of its violation (joint, index, t, quantity,
#: value, limit, bound, unit); such a rollout also has diverged = true, diverged_at = t and reason = the verdict line
ATTR_ENVELOPE_VIOLATION = "envelope_violation"
#: attribute of /model: JSON of the safety envelope of every trial (q_min, q_max, dq_max, u_max per joint / input,
#: null where not bounded); absent when no envelope was checked (safety.enabled false, files written before it)
ATTR_SAFETY_ENVELOPE = "safety_envelope"
#: the root status of a run stopped by the safety envelope (its message is the one-line verdict)
STATUS_UNSAFE = "unsafe"


def trial_name(j: int) -> str:
    """The group name of learning trial j under /iterations (``0000``, ``0001``, ...)."""
    return f"{int(j):04d}"


def trial_path(j: int | None) -> str:
    """The path of trial ``j`` in a run file; ``None`` is the evaluation rollout."""
    return EVALUATION if j is None else f"{ITERATIONS}/{trial_name(j)}"


# ------------------------------------------------------------------------------------------- sweep table
STATUS_LEN = 8  # the longest status (complete / diverged / error), the width of schema-2 tables' status column
#: the result columns of /table after the swept axes (``kappa``: each point's own kappa, from schema 3 on)
TABLE_RESULT_COLUMNS = ("status", "final_rms", "iterations_done", "iterations_to_tol", "stable", "stiffness_distance",
                        "wall_s", "kappa")

# ------------------------------------------------------------------------------------------- dimensions
#: dimension name -> what its coordinate dataset holds
DIMS = {
    "time": "t, the sample instants of every rollout [s]",
    "joint": "joint names (the arm's movable joints, in the model's order)",
    "joint_col": "joint names (second joint axis of an n x n matrix)",
    "input": "names of the actuated joints (the inputs u)",
    "output": "output names y_1 .. y_p",
    "output_col": "output names (second output axis of a p x p matrix)",
    "derivative": "derivative order i of y^(i), 0 .. r",
    "trial": "learning trial index j",
    "link": "index of the body after each joint",
    "xyz": "Cartesian axis",
    "xyz_col": "Cartesian axis (second axis of a 3 x 3 matrix)",
    "state": "index of the linearised state (q, q') at the equilibrium",
    "state_col": "index of the linearised state (second axis of A)",
    "closed_state": "index of the closed-loop step's state (q, q'[, y''_prev])",
    "closed_state_col": "index of the closed-loop step's state (second axis)",
    "mode": "index of an eigenvalue of the open-loop A (and its linear closed-loop counterpart)",
    "closed_mode": "index of an eigenvalue of the closed-loop step map",
    "growth_step": "row of the growth curve",
    "byte": "byte offset in a stored file",
    "growth_column": "column of the growth curve: 0 = j, 1 = lower bound of ||T^j||",
    "point": "sweep point (row of /table)",
    "path_point": "point k of the quasi-static path along the reference (/diagnosis)",
    "crossing": "zero crossing of det D(x) along the quasi-static path",
    "gain_change": "sign change of the static gain along the quasi-static path",
    "event_column": "column of a path event: 0 = t [s], 1.. = y there",
    "zero": "index of a finite transmission zero at the final pose",
    "feedback_kind": "feedback kind: 0 = paper, 1 = pd, 2 = state (the group's attribute kinds names them)",
}

# ------------------------------------------------------------------------------------------- datasets
#: units tokens replaced per file: the joints' unit (rad, or m for prismatic joints), the output's, the inputs'
JOINT_U, OUTPUT_U, INPUT_U = "{q}", "{y}", "{u}"

#: (group kind, dataset name) -> (units, dims, description). Group kinds: rollout, reference, model, law, summary,
#: stability, diagnostics, root, point. Units with {q}, {y}, {u} are filled in per file; a derivative axis adds /s^i.
DATASETS: dict[tuple[str, str], tuple[str, tuple[str, ...], str]] = {
    ("rollout", "t"): ("s", ("time",), "sample instants t_k = k dt (a hard link to /reference/t)"),
    ("rollout", "q"): (JOINT_U, ("time", "joint"), "joint coordinates q(t); NaN after a divergence"),
    ("rollout", "dq"): (JOINT_U + "/s", ("time", "joint"), "joint velocities q'(t)"),
    ("rollout", "ddq"): (JOINT_U + "/s^2", ("time", "joint"), "joint accelerations q''(t) of the plant"),
    ("rollout", "u"): (INPUT_U, ("time", "input"), "applied input u_j = u_ff + u_fb"),
    ("rollout", "u_ff"): (INPUT_U, ("time", "input"), "feedforward w_j of this trial"),
    ("rollout", "u_fb"): (INPUT_U, ("time", "input"), "feedback part Lfb e_fb of the input"),
    ("rollout", "y"): (OUTPUT_U + "/s^i", ("time", "output", "derivative"),
                       "output y and its derivatives y', y'' (y'' is the plant's)"),
    ("rollout", "e"): (OUTPUT_U + "/s^2", ("time", "output"),
                       "feedforward composite error sum_i Ups_ff,i (y_d^(i) - y^(i)) (the one learned from)"),
    ("rollout", "e_fb"): (OUTPUT_U + "/s^2", ("time", "output"),
                          "feedback composite error sum_i Ups_fb,i (y_d^(i) - y^(i))"),
    ("rollout", "D"): (OUTPUT_U + "/s^2/" + INPUT_U, ("time", "output", "input"),
                       "decoupling matrix D(x) = dh/dq M^-1 S of the controller's model"),
    ("rollout", "D_plant"): (OUTPUT_U + "/s^2/" + INPUT_U, ("time", "output", "input"),
                             "decoupling matrix D(x) of the simulated plant (model error)"),
    ("rollout", "noise"): (OUTPUT_U + "/s^i", ("time", "output", "derivative"),
                           "measurement noise added to y, y', y'' (what the law saw minus the plant's)"),
    ("reference", "t"): ("s", ("time",), "sample instants t_k = k dt"),
    ("reference", "y_d"): (OUTPUT_U + "/s^i", ("time", "output", "derivative"),
                           "reference y_d and its derivatives up to order r"),
    ("reference", "source"): ("byte", ("byte",), "bytes of the reference file (reference.path) the run read; attrs "
                              "path, sha256, derivatives"),
    ("model", "urdf"): ("", (), "URDF text of the arm"),
    ("model", "joint_names"): ("", ("joint",), "names of the movable joints"),
    ("model", "actuated"): ("", ("input",), "names of the actuated joints"),
    ("model", "K"): (INPUT_U + "/" + JOINT_U, ("joint",), "joint stiffness K (diagonal)"),
    ("model", "H"): (INPUT_U + " s/" + JOINT_U, ("joint",), "joint damping H (diagonal)"),
    ("model", "q_rest"): (JOINT_U, ("joint",), "spring rest angles"),
    ("model", "S"): ("1", ("joint", "input"), "input selection S (tau = S u)"),
    ("model", "C"): ("1", ("output", "joint"), "output matrix of a linear output y = C q"),
    ("model", "gravity"): ("m/s^2", ("xyz",), "gravity vector"),
    ("model", "link_mass"): ("kg", ("link",), "mass of the body after each joint"),
    ("model", "link_com"): ("m", ("link", "xyz"), "centre of mass of each body in its joint frame"),
    ("model", "link_inertia"): ("kg m^2", ("link", "xyz", "xyz_col"), "rotational inertia of each body about its CoM"),
    ("law", "ups_fb"): ("1/s^(r-i)", ("derivative", "output", "output_col"), "feedback weights Ups_fb,i"),
    ("law", "ups_ff"): ("1/s^(r-i)", ("derivative", "output", "output_col"), "feedforward weights Ups_ff,i"),
    ("summary", "rms"): (OUTPUT_U, ("trial",), "RMS of y_d - y per learning trial"),
    ("stability", "q_eq"): (JOINT_U, ("joint",), "final equilibrium q"),
    ("stability", "u_eq"): (INPUT_U, ("input",), "input holding the final equilibrium"),
    ("stability", "residual"): (INPUT_U, (), "largest static torque residual at the equilibrium"),
    ("stability", "A"): ("1/s", ("state", "state_col"), "open-loop state matrix A of eq. (10)"),
    ("stability", "B"): ("1", ("state", "input"), "input matrix B of eq. (10)"),
    ("stability", "C"): ("1", ("output", "state"), "output matrix C of eq. (10)"),
    ("stability", "eig_open"): ("1/s", ("mode",), "open-loop eigenvalues of A"),
    ("stability", "n_unstable"): ("1", (), "open-loop eigenvalues with positive real part"),
    ("stability", "stabilizable"): ("1", (), "Prop. 1: unstable modes <= r m"),
    ("stability", "A_closed"): ("1", ("closed_state", "closed_state_col"), "the core's step map at rest, per step"),
    ("stability", "eig_closed"): ("1/s", ("closed_mode",), "closed-loop eigenvalues as implemented, log(z)/dt"),
    ("stability", "eig_closed_discrete"): ("1", ("closed_mode",), "closed-loop eigenvalues z per step"),
    ("stability", "eig_closed_linear_counterpart"): ("1/s", ("mode",), "closed-loop eigenvalues of the linear law"),
    ("stability", "closed_loop_agreement"): ("1/s", (), "largest distance between the two closed-loop spectra"),
    ("stability", "n_unstable_closed"): ("1", (), "closed-loop eigenvalues outside the stable region"),
    ("stability", "stable_closed"): ("1", (), "closed loop stable as implemented"),
    ("stability", "K_open"): (INPUT_U + "/" + JOINT_U, ("joint", "joint_col"), "open-loop stiffness K"),
    ("stability", "K_closed"): (INPUT_U + "/" + JOINT_U, ("joint", "joint_col"),
                                "closed-loop stiffness K_fb = K - S du/dq at the rest point"),
    ("stability", "stiffness_distance"): (INPUT_U + "/" + JOINT_U, (), "||K - K_fb||_2"),
    ("stability", "kappa"): (INPUT_U + "/" + JOINT_U, (), "bound kappa on ||K - K_fb||_2"),
    ("stability", "stiffness_ok"): ("1", (), "||K - K_fb||_2 <= kappa"),
    ("stability", "feedback_scale"): ("1", (), "feedback scale Gamma_fb used"),
    ("diagnostics", "D_min"): (OUTPUT_U + "/s^2/" + INPUT_U, ("trial",), "smallest D(x) (or singular value) per trial"),
    ("diagnostics", "D_max"): (OUTPUT_U + "/s^2/" + INPUT_U, ("trial",), "largest D(x) (or singular value) per trial"),
    ("diagnostics", "D_sign"): ("1", ("trial",), "sign of det D(x) over the trial (0: it changes)"),
    ("diagnostics", "rho_ff_max"): ("1", ("trial",), "largest pointwise |I - Lff Ups D| per trial"),
    ("diagnostics", "rho_fb_max"): ("1", ("trial",), "largest pointwise 1/|I + Lfb Ups D| per trial"),
    ("diagnostics", "spectral_radius"): ("1", (), "spectral radius of the lifted trial map T"),
    ("diagnostics", "sigma_max"): ("1", (), "largest singular value of T"),
    ("diagnostics", "growth"): ("1", (), "max_j ||T^j|| over the horizon looked at"),
    ("diagnostics", "growth_iterations"): ("1", (), "horizon j of the growth bound"),
    ("diagnostics", "samples"): ("1", (), "samples of the trial grid the certificate used"),
    ("diagnostics", "dt"): ("s", (), "step of the certificate's grid"),
    ("diagnostics", "growth_curve"): ("1", ("growth_step", "growth_column"), "(j, lower bound of ||T^j||) rows"),
    ("diagnostics", "stiffness_max"): (INPUT_U + "/" + JOINT_U, ("trial",),
                                       "largest ||K - K_fb(t)||_2 = ||S du/dq|| along each learning trial"),
    ("diagnostics", "stiffness_max_t"): ("s", ("trial",), "time of the largest ||K - K_fb(t)||_2 per trial"),
    ("diagnostics", "stiffness_every"): ("1", ("trial",), "coarse sampling step k of the path's stiffness "
                                                         "(then every sample around the peak)"),
    ("diagnostics", "stiffness_max_evaluation"): (INPUT_U + "/" + JOINT_U, (),
                                                  "largest ||K - K_fb(t)||_2 along the evaluation rollout"),
    ("diagnostics", "stiffness_max_t_evaluation"): ("s", (), "time of the evaluation's largest ||K - K_fb(t)||_2"),
    ("diagnostics", "stiffness_ok"): ("1", (), "||K - K_fb|| <= kappa at the final equilibrium and along every "
                                               "trial and the evaluation"),
    ("diagnostics", "tolerance"): (OUTPUT_U, (), "RMS tolerance of the certificate's fixed point"),
    ("diagnostics", "predicted_rms_final"): (OUTPUT_U, (), "predicted RMS of y_d - y at the learning's fixed point"),
    ("diagnostics", "predicted_rms_after"): (OUTPUT_U, (), "predicted RMS after predicted_after_updates more updates"),
    ("diagnostics", "predicted_after_updates"): ("1", (), "updates the 'after' prediction iterates"),
    ("diagnostics", "fixed_point_residual"): ("1", (), "relative GMRES residual of the fixed point"),
    ("diagnosis", "t"): ("s", ("path_point",), "instants t_k of the quasi-static path"),
    ("diagnosis", "y"): (OUTPUT_U, ("path_point", "output"), "y_d(t_k), the output each equilibrium holds"),
    ("diagnosis", "q"): (JOINT_U, ("path_point", "joint"), "quasi-static poses q_k"),
    ("diagnosis", "u"): (INPUT_U, ("path_point", "input"), "static inputs u_k holding them"),
    ("diagnosis", "det_D"): ("(" + OUTPUT_U + "/s^2/" + INPUT_U + ")^p", ("path_point",),
                             "det D(q_k) at rest, D = dh/dq M^-1 S (smallest singular value if p != m)"),
    ("diagnosis", "D_crossings"): ("s|" + OUTPUT_U, ("crossing", "event_column"),
                                   "(t, y) of each zero crossing of det D, interpolated between path points"),
    ("diagnosis", "max_re_open"): ("1/s", ("path_point",), "largest real part of eig(A) of (10) at q_k"),
    ("diagnosis", "max_re_zero"): ("1/s", ("path_point",),
                                   "largest real part of a finite transmission zero at q_k (> 0: non-minimum phase)"),
    ("diagnosis", "zeros_final"): ("1/s", ("zero",), "finite transmission zeros at the final pose"),
    ("diagnosis", "static_gain_det"): ("(" + OUTPUT_U + "/" + INPUT_U + ")^p", ("path_point",),
                                       "det of the static gain -C A^-1 B of (10) at q_k"),
    ("diagnosis", "gain_sign_changes"): ("s|" + OUTPUT_U, ("gain_change", "event_column"),
                                         "(t, y) where the static gain changes sign (u(y) not monotone)"),
    ("diagnosis", "kind_final"): ("1", ("feedback_kind",), "a gain within kappa stabilises the final equilibrium"),
    ("diagnosis", "kind_path"): ("1", ("feedback_kind",), "one gain within kappa stabilises every path point"),
    ("diagnosis", "kind_min_distance"): (INPUT_U + "/" + JOINT_U, ("feedback_kind",),
                                         "smallest ||K - K_fb||_2 of a gain stabilising the final equilibrium"),
    ("root", "config"): ("", (), "the YAML config text as given"),
    ("root", "config_resolved"): ("", (), "JSON of the validated config (defaults filled in, --set applied)"),
    ("root", "sweep"): ("", (), "the sweep YAML text"),
    ("root", "table"): ("", ("point",), "one row per finished point: swept values and results (units per column)"),
    ("point", "config_resolved"): ("", (), "JSON of the point's validated config"),
}

#: what schema 3 adds to a run file (members of the root, attributes of groups): a rerun of an older file has them
#: in addition, which is not a difference of the replay
ADDED_IN_3_ROOT = frozenset(DIMS)
#: what the path diagnosis adds to a run file's root (issue 22): a rerun of an older file has them in addition
ADDED_DIAGNOSIS_ROOT = frozenset({DIAGNOSIS, "path_point", "crossing", "gain_change", "event_column", "zero",
                                  "feedback_kind"})
ADDED_IN_3_ATTRS = {"/model": frozenset({"joint_units"}), "/controller_model": frozenset({"joint_units"})}

#: group kind of the groups of a run file by path (trial groups are recognised by their parent)
GROUP_KIND = {MODEL: "model", CONTROLLER_MODEL: "model", LAW: "law", REFERENCE: "reference", SUMMARY: "summary",
              STABILITY: "stability", DIAGNOSTICS: "diagnostics", DIAGNOSIS: "diagnosis", EVALUATION: "rollout"}
