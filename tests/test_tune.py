"""ilcrun tune and certify's likely fix: a tuned short problem learns and certifies, the problem is kept exactly, an
infeasible kappa gives the binding constraint, the CLI end to end (exit codes, no partial or clobbered YAML)."""

from __future__ import annotations

import copy
import math
import re

import numpy as np
import pytest
import yaml
from conftest import short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import config_from_dict, load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.tuning.search import TuneError, tune

runner = CliRunner()


def _literal_short(tmp_path, **changes):
    """The paper's literal Table I gains (which lose the relative degree in trial 0) on a short horizon."""
    raw = short_raw(**{"controller.feedback.scale": 1.0, **changes})
    p = tmp_path / "lit.yaml"
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p, raw


# the searches are bounded by counts, not by the wall time (budget=inf): their results do not depend on the load of
# the machine. LAWS: the feedforward laws of the fast tier's search (two batches); the full search is marked slow
LAWS = 48


def _bounded_tune(real):
    """``tune`` as the CLI calls it, with the wall-time budget replaced by the bound of LAWS feedforward laws."""
    def bounded(*a, budget, **k):
        assert budget == 300.0  # the CLI's default --budget reaches tune
        return real(*a, budget=math.inf, max_candidates=LAWS, **k)
    return bounded


@pytest.fixture(scope="module", params=[pytest.param(LAWS, id=f"{LAWS}-laws"),
                                        pytest.param(None, id="every-law", marks=pytest.mark.slow)])
def tuned(request, tmp_path_factory):
    p, raw = _literal_short(tmp_path_factory.mktemp("tune"))
    return p, raw, tune(load_config(p), budget=math.inf, max_candidates=request.param)


def test_tuned_short_problem_learns_certifies_and_keeps_the_problem(tuned):
    p, raw, res = tuned
    c = res.chosen
    assert c.verdict.startswith("converges") and c.learns
    assert c.rms[-1] <= 0.5 * c.rms[0] and c.stiffness_distance <= raw["controller"]["kappa"]
    # everything but the controller section and u0 is the input's
    a, b = copy.deepcopy(raw), copy.deepcopy(res.raw)
    for d in (a, b):
        d.pop("u0", None)
        kappa = d["controller"].get("kappa")
        d["controller"] = {"kappa": kappa}
    assert a == b
    # the written YAML runs as said: a real run of it gives the RMS the header reports
    cfg = yaml.safe_load(res.yaml_text)
    header = [ln for ln in res.yaml_text.splitlines() if ln.startswith("#   RMS per trial")][0]
    reported = [float(x) for x in header.split(":")[1].split(",")]
    exp = Experiment(config_from_dict(cfg, base_dir=p.parent))
    got = exp.run().rms
    np.testing.assert_allclose(got, reported, rtol=1e-3)
    # the starting point (the literal gains) did not learn, and the header says so
    assert res.start is not None and not res.start.learns
    # (its runaway leaves the safety envelope in trial 0, before the relative degree is lost)
    assert "the config's own controller: trial 0 left the safety envelope: joint" in res.yaml_text


def test_infeasible_kappa_names_the_binding_constraint(tmp_path):
    p, raw = _literal_short(tmp_path, **{"controller.kappa": 0.05})
    with pytest.raises(TuneError) as ei:
        tune(load_config(p), budget=math.inf, max_candidates=LAWS)
    msg = str(ei.value)
    m = re.match(r"no stable feedback within kappa = 0\.05: the smallest \|\|K - K_fb\|\| of a stabilising scale is "
                 r"([0-9.e+-]+)", msg)
    assert m and float(m.group(1)) > 0.05, msg


def test_tune_cli_end_to_end(tmp_path, monkeypatch):
    import ilcrun.tuning.search as tmod

    monkeypatch.setattr(tmod, "tune", _bounded_tune(tmod.tune))
    p, raw = _literal_short(tmp_path)
    out = tmp_path / "tuned.yaml"
    r = runner.invoke(app, ["tune", str(p), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    text = out.read_text()
    assert text.startswith("# tuned by ilcrun tune") and "# chosen:" in text and "certificate: converges" in text
    assert load_config(out).config.controller.gain_rule == "paper"
    before = out.read_bytes()
    r = runner.invoke(app, ["tune", str(p), "-o", str(out), "-q"])        # exists, no --force: refused, untouched
    assert r.exit_code == 2 and "exists" in r.output and out.read_bytes() == before
    bad, _ = _literal_short(tmp_path, **{"controller.kappa": 0.05})
    r = runner.invoke(app, ["tune", str(bad), "-o", str(tmp_path / "no.yaml"), "-q"])
    # a verdict (exit 1): the diagnosis of the problem, then the one line naming the binding constraint
    errors = [ln for ln in r.output.strip().splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(errors) == 1 and "no stable feedback within kappa" in errors[0], r.output
    assert not (tmp_path / "no.yaml").exists()

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(tmod, "tune", interrupted)
    r = runner.invoke(app, ["tune", str(p), "-o", str(tmp_path / "int.yaml"), "-q"])
    assert r.exit_code == 130 and not list(tmp_path.glob("*int.yaml*"))


def test_certify_names_a_fix_that_improves_the_certificate(tmp_path):
    """An explosive transient (eps 0.95, no Q-filter): certify exits 1 and names one change; applying it lowers
    the transient growth the certificate reports."""
    import json

    raw = short_raw(**{"controller.epsilon": 0.95})
    raw["controller"].pop("qfilter", None)
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    r = runner.invoke(app, ["certify", str(p), "--json"])
    assert r.exit_code == 1, r.output
    out = json.loads(r.output)
    assert not out["verdict"].startswith("converges") and out["likely_fix"].startswith("likely fix: ")
    r2 = runner.invoke(app, ["certify", str(p), "--json"] + [a for s_ in out["likely_fix_set"] for a in ("--set", s_)])
    out2 = json.loads(r2.output)
    better = out2["verdict"].startswith("converges") or (out2["spectral_radius"] < 1 and out2["growth"] < out["growth"])
    assert better, (out["likely_fix"], out2)
    assert out2["verdict"] in out["likely_fix"].split("->")[1]  # the line said what the change gives


def test_a_search_past_its_budget_says_so(tmp_path):
    """--budget is not a hard bound (the feedback scan, the first batch and the certificates of the best laws always
    run): --budget 5 on the paper's case took 19 s and said nothing about it. Now a note says how long it took; the
    tuned YAML is written as before."""
    p, _ = _literal_short(tmp_path)
    out = tmp_path / "t.yaml"
    r = runner.invoke(app, ["tune", str(p), "--budget", "1", "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    got = re.search(r"note: the search took (\d+) s, past the budget of 1 s \(the feedback scan, the first batch of "
                    r"learning runs and the certificates of the best laws always run\)", text)
    assert got and int(got.group(1)) >= 1, text
    assert out.is_file() and f"wrote {out}" in text
    assert "--budget" in runner.invoke(app, ["tune", "--help"]).output
