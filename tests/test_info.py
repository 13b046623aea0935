"""ilcrun info: every number against an independent computation from Pinocchio and the config."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import ROOT
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.model.arm import resolve_urdf

runner = CliRunner()
CONFIGS = sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))


def _info(args) -> dict:
    r = runner.invoke(app, ["info", *args, "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.output)


def _per_joint(v, n):
    return np.full(n, float(v[0])) if len(v) == 1 else np.asarray(v, float)


def _pin_model(cfg_path: Path):
    """The config's arm built here from the URDF with Pinocchio alone (springs, dampers, gravity from the YAML)."""
    lc = load_config(cfg_path)
    rc = lc.config.robot
    model = pin.buildModelFromUrdf(str(resolve_urdf(rc.urdf, lc.base_dir)))
    model.gravity.linear = np.asarray(rc.gravity, float)
    model.armature = _per_joint(rc.armature, model.nv)
    n = model.nv
    names = list(model.names[1:])
    S = np.zeros((n, len(rc.actuated)))
    for k, a in enumerate(rc.actuated):
        S[model.joints[model.getJointId(a)].idx_v, k] = 1.0
    C = np.asarray(lc.config.output.C, float) if lc.config.output.C else np.ones((1, n))
    return lc, model, names, S, C, _per_joint(rc.stiffness, n), _per_joint(rc.damping, n), _per_joint(rc.rest, n)


# the fast slice: the paper's arm and two motors on three links
INFO_SLOW = {"three_link.yaml", "from_file.yaml", "periodic.yaml", "double_pendulum.yaml", "two_link_literal.yaml"}
assert INFO_SLOW <= set(CONFIGS), "a config of the slow slice was renamed"


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow if n in INFO_SLOW else ()) for n in CONFIGS])
def test_info_of_each_shipped_config(name):
    """Joints, masses, D(x0) = C M^-1 S, the equilibrium (C q = y_f, passive joints in static balance, u the
    actuated static torque) and the open-loop eigenvalues against a central-difference Jacobian of
    q'' = ABA(q, q', S u - K (q - q_rest) - H q') at the equilibrium."""
    path = ROOT / "configs" / name
    d = _info([str(path)])
    lc, model, names, S, C, K, H, rest = _pin_model(path)
    n = model.nv
    data = model.createData()
    assert [j["name"] for j in d["joints"]] == names
    assert [j["name"] for j in d["joints"] if j["actuated"]] == list(lc.config.robot.actuated)
    assert d["passive"] == [x for x in names if x not in lc.config.robot.actuated]
    assert np.allclose([j["stiffness"] for j in d["joints"]], K) and np.allclose([j["damping"] for j in d["joints"]], H)
    assert np.allclose([j["rest"] for j in d["joints"]], rest)
    assert np.allclose([ln["mass"] for ln in d["links"]], [model.inertias[i].mass for i in range(1, model.njoints)])
    assert {f["name"] for f in d["frames"]} == {f.name for f in model.frames} - {"universe"}
    q0 = _per_joint(lc.config.q0, n)
    M = pin.crba(model, data, q0)
    M = np.triu(M) + np.triu(M, 1).T
    D = C @ np.linalg.solve(M, S)
    assert np.allclose(d["D_q0"]["value"], D, rtol=1e-12, atol=1e-12)
    assert np.isclose(d["D_q0"]["det"], np.linalg.det(D), rtol=1e-10)
    assert np.isclose(d["D_q0"]["cond"], np.linalg.cond(D), rtol=1e-10)
    e = d["equilibrium"]
    q, u = np.asarray(e["q"]), np.asarray(e["u"])
    yf = np.asarray(d["reference"]["y_f"])
    assert np.allclose(C @ q, yf, atol=1e-9)
    tau = pin.computeGeneralizedGravity(model, data, q) + K * (q - rest)
    assert np.allclose(tau, S @ u, atol=1e-9)  # passive rows balanced, actuated rows carried by u
    # open loop: central differences of the continuous dynamics at (q, 0) with u held
    def f(x):
        qq, vv = x[:n], x[n:]
        return np.concatenate([vv, pin.aba(model, data, qq, vv, S @ u - K * (qq - rest) - H * vv)])
    x0 = np.concatenate([q, np.zeros(n)])
    h = 1e-6
    A = np.column_stack([(f(x0 + h * ei) - f(x0 - h * ei)) / (2 * h) for ei in np.eye(2 * n)])
    ev = np.linalg.eigvals(A)
    ev = ev[np.lexsort((ev.imag, ev.real))]
    got = np.array([complex(a, b) for a, b in e["eig_open"]])
    scale = np.max(np.abs(ev))
    # the core's RK4 step: log(z)/dt = lambda + O((lambda dt)^4 lambda)
    assert np.max(np.abs(got - ev)) < 1e-5 * scale, (got, ev)
    assert e["n_unstable"] == int(np.sum(ev.real > 1e-9))
    # the rich table: the same numbers, a line with the equilibrium
    r = runner.invoke(app, ["info", str(path)])
    assert r.exit_code == 0 and "final equilibrium q_eq [rad]" in r.output and "D(x0) = J M^-1 S" in r.output


def test_info_frame_output_and_set():
    """--set applies as for run; the tip's frame angle is q1 + q2 on this arm: the same D(x0)."""
    cfg = str(ROOT / "configs" / "two_link.yaml")
    lin = _info([cfg])
    fa = _info([cfg, "--set", "output={kind: frame_angle, frame: tip}", "--set", "q0=[0.3, -0.2]"])
    lin2 = _info([cfg, "--set", "q0=[0.3, -0.2]"])
    assert np.allclose(fa["D_q0"]["value"], lin2["D_q0"]["value"], rtol=1e-10)
    assert not np.allclose(lin["D_q0"]["value"], lin2["D_q0"]["value"])
    assert fa["output"]["description"]["kind"] == "frame_angle"


def test_info_bare_urdf(tmp_path):
    """--urdf without a config: joints, frames and masses only (no springs, no equilibrium)."""
    d = _info(["--urdf", "three_link.urdf"])
    assert [j["name"] for j in d["joints"]] == ["shoulder", "elbow", "wrist"]
    assert "actuated" not in d and "equilibrium" not in d
    assert np.isclose(d["total_mass"], 3 * 0.55)
    tip = next(f for f in d["frames"] if f["name"] == "tip")
    assert np.allclose(tip["position_at_zero"], [0, 0, -3 * 0.089])
    r = runner.invoke(app, ["info", "--urdf", "two_link.urdf"])
    assert r.exit_code == 0 and "shoulder" in r.output and "tip_fixed" in r.output


@pytest.mark.parametrize("args,pattern", [
    ([], "give a config file or --urdf PATH"),
    (["--urdf", "nothere.urdf"], "robot.urdf = 'nothere.urdf': file not found"),
    (["configs/two_link.yaml", "--set", "controller.epsilon=2"], "controller.epsilon = 2: must be in the open interval"),
    (["--urdf", "two_link.urdf", "--set", "q0=1"], "--set needs a config file"),
])
def test_info_bad_input_exit_2(args, pattern, monkeypatch):
    monkeypatch.chdir(ROOT)
    r = runner.invoke(app, ["info", *args])
    assert r.exit_code == 2 and pattern in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1


def test_readme_arm_section_is_generated():
    """The docs' joint and frame names of the shipped arms (docs/reference/arms.md) are the output of
    benchmarks/arm_names.py."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("arm_names", ROOT / "benchmarks" / "arm_names.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = (ROOT / "docs" / "reference" / "arms.md").read_text()
    begin, end = text.index(mod.BEGIN), text.index(mod.END)
    assert text[begin:end + len(mod.END)] == mod.section()


def test_info_urdf_type_merged_links_folder_and_urdf_hint(tmp_path, monkeypatch):
    """A continuous joint is printed by its URDF type (Pinocchio's RUBY beside it); a link attached by a fixed joint
    is named as merged into its joint body; --urdf with a folder says so; a URDF given as the config hints at --urdf."""
    text = (ROOT / "robots" / "two_link.urdf").read_text().replace('type="revolute"', 'type="continuous"', 1)
    (tmp_path / "cont.urdf").write_text(text)
    d = _info(["--urdf", str(tmp_path / "cont.urdf")])
    assert [j["urdf_type"] for j in d["joints"]] == ["continuous", "revolute"], d["joints"]
    assert d["joints"][0]["type"] == "JointModelRUBY"
    assert [ln["merged_links"] for ln in d["links"]] == [[], ["tip"]]
    r = runner.invoke(app, ["info", "--urdf", str(tmp_path / "cont.urdf")])
    out = " ".join(r.output.split())  # the table wraps its cells: the type's two words may be on two lines
    assert r.exit_code == 0 and "continuous" in out and "(RUBY)" in out and "link2 + tip" in out, r.output
    assert "include the links attached to it by fixed joints" in out, r.output
    r = runner.invoke(app, ["info", "--urdf", str(tmp_path)])
    assert r.exit_code == 2 and "is a folder, not a URDF file" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1
    r = runner.invoke(app, ["info", str(tmp_path / "cont.urdf")])
    msg = " ".join(r.output.split())
    assert r.exit_code == 2 and "is a URDF, not a config; use ilcrun info --urdf" in msg, r.output
