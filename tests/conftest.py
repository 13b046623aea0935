"""Shared fixtures: the paper's arm and small, fast experiment configs; the test tiers (markers) and the Hypothesis
profiles.

Tiers: a default ``pytest`` deselects the markers ``slow``, ``process``, ``faults`` and ``dask`` (pyproject.toml's
addopts); ``pytest -m ""`` runs everything. Tests are marked where they are defined, except that
:func:`pytest_collection_modifyitems` marks whole files listed in :data:`FILE_TIERS` and every test that uses a
fixture listed in :data:`FIXTURE_TIERS` (the fork server of fault injection, a real Dask cluster).

Hypothesis: the profile is ``$HYPOTHESIS_PROFILE`` (default ``dev``). ``ci`` has the full example counts, ``dev``
a tenth of them; a test asks for its count with :func:`examples`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import settings

ROOT = Path(__file__).resolve().parent.parent
PAPER = dict(m=0.55, J=0.01, l=0.089, a=0.085, g=9.81)

# ----------------------------------------------------------------------------------------------------- tiers

# a file whose every test is one tier (none today: every file with expensive tests also has fast ones)
FILE_TIERS: dict[str, str] = {}
# a test that uses one of these fixtures is of that tier
FIXTURE_TIERS = {"forker": "faults", "cluster": "dask"}


_PROBE_HEAD = """
import json, runpy, sys
sys.argv = ["ilcrun"] + sys.argv[1:]
code = 0
try:
    runpy.run_module("ilcrun", run_name="__main__")
except SystemExit as exc:
    code = exc.code
"""


def cli_probe(args: list[str], cwd: Path, report: str, env: dict | None = None, timeout: float = 600):
    """Run ``ilcrun ARGS`` as ``python -m ilcrun`` does, in a fresh interpreter in ``cwd`` (this checkout first on
    the path), then evaluate the Python code ``report``, which sets the dict ``probe`` (what the process imported,
    say). Returns (``{"code": exit code, **probe}``, the finished process)."""
    import json
    import subprocess
    import sys

    if env is None:
        env = dict(os.environ)
    env = dict(env, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    script = _PROBE_HEAD + report + '\nprint("PROBE " + json.dumps({"code": code, **probe}))\n'
    proc = subprocess.run([sys.executable, "-c", script, *map(str, args)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("PROBE ")), None)
    assert line is not None, proc.stderr
    return json.loads(line[len("PROBE "):]), proc


def pytest_collection_modifyitems(config, items):
    for item in items:
        tier = FILE_TIERS.get(item.path.name)
        if tier:
            item.add_marker(getattr(pytest.mark, tier))
        for name in getattr(item, "fixturenames", ()):
            if name in FIXTURE_TIERS:
                item.add_marker(getattr(pytest.mark, FIXTURE_TIERS[name]))


# ------------------------------------------------------------------------------------------------ hypothesis

# ci: today's example counts; dev (the default tier between two edits): a tenth of them, at least 5
PROFILES = {"ci": 1.0, "dev": 0.1}
for _name, _share in PROFILES.items():
    settings.register_profile(_name, max_examples=max(5, int(100 * _share)))
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "dev")
if PROFILE not in PROFILES:
    raise pytest.UsageError(f"HYPOTHESIS_PROFILE={PROFILE!r}: one of {', '.join(PROFILES)}")
settings.load_profile(PROFILE)


def examples(ci: int) -> int:
    """The number of examples of a test that has ``ci`` of them in the ci profile: scaled by the profile's
    ``max_examples`` (100 in ci)."""
    return max(5, round(ci * settings.default.max_examples / 100))


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def arm():
    from ilcrun.model.arm import ArmModel

    return ArmModel((ROOT / "robots" / "two_link.urdf").read_text(), ["shoulder"], [0.5, 0.5], [0.1, 0.1])


def paper_raw() -> dict:
    return yaml.safe_load((ROOT / "configs" / "two_link_literal.yaml").read_text())


def short_raw(**changes) -> dict:
    """The paper's case on a short horizon with a coarse step and a stable law (feedback scale -0.5)."""
    raw = paper_raw()
    raw["horizon"] = 2.0
    raw["dt"] = 0.005
    raw["reference"]["tf"] = 1.0
    raw["iterations"] = 3
    raw["controller"]["feedback"]["scale"] = -0.5
    raw["disturbances"][0]["t"] = 1.5
    raw["robot"]["urdf"] = str(ROOT / "robots" / "two_link.urdf")
    # Table I's feedforward weights anti-learn here (README): the newest update w_J (the default evaluation) leaves
    # the relative degree in this short case's evaluation; the tests built on it were written for w_{J-1}
    raw["evaluation_feedforward"] = "last_trial"
    for k, v in changes.items():
        cur = raw
        parts = k.split(".")
        for p in parts[:-1]:
            cur = cur[int(p)] if isinstance(cur, list) else cur.setdefault(p, {})
        if isinstance(cur, list):
            cur[int(parts[-1])] = v
        else:
            cur[parts[-1]] = v
    return raw


@pytest.fixture
def short_config(tmp_path) -> Path:
    p = tmp_path / "short.yaml"
    p.write_text(yaml.safe_dump(short_raw(), sort_keys=False))
    return p


@pytest.fixture(scope="session")
def short_run(tmp_path_factory) -> Path:
    """A complete run file of :func:`short_raw` (``ilcrun run``), shared by the session: read it or copy it
    (``shutil.copyfile`` to ``tmp_path``), never write it; the session checks at its end that it is unchanged."""
    import hashlib

    from typer.testing import CliRunner

    from ilcrun.cli import app

    d = tmp_path_factory.mktemp("short_run")
    cfg = d / "short.yaml"
    cfg.write_text(yaml.safe_dump(short_raw(), sort_keys=False))
    out = d / "short.h5"
    r = CliRunner().invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    yield out
    assert hashlib.sha256(out.read_bytes()).hexdigest() == digest, f"a test wrote the shared {out}"


def closed_form_two_link(q, dq, p=PAPER):
    """Independent Lagrangian derivation for the planar 2-link arm hanging down at q = 0.

    Link i: mass m, inertia J about its CoM, CoM at distance a from its joint, length l.
    CoM heights z1 = -a cos q1, z2 = -l cos q1 - a cos(q1 + q2); V = m g (z1 + z2).
    Returns M(q), C(q, dq) dq and G(q).
    """
    m, J, l, a, g = p["m"], p["J"], p["l"], p["a"], p["g"]
    q1, q2 = q
    c2, s2 = np.cos(q2), np.sin(q2)
    M11 = J + m * a**2 + J + m * (l**2 + a**2 + 2 * l * a * c2)
    M12 = J + m * (a**2 + l * a * c2)
    M22 = J + m * a**2
    M = np.array([[M11, M12], [M12, M22]])
    h = m * l * a * s2
    Cdq = np.array([-h * (2 * dq[0] * dq[1] + dq[1] ** 2), h * dq[0] ** 2])
    G = np.array([
        m * g * a * np.sin(q1) + m * g * (l * np.sin(q1) + a * np.sin(q1 + q2)),
        m * g * a * np.sin(q1 + q2),
    ])
    return M, Cdq, G
