"""Fuzzing the config loader and `ilcrun run`: random and mutated configs never raise anything but the one-line
IlcrunError (exit code 2), or build and run (exit code 0)."""

from __future__ import annotations

import copy
import tempfile
from pathlib import Path

import yaml
from conftest import examples, short_raw
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.errors import IlcrunError
from ilcrun.experiment.experiment import Experiment

runner = CliRunner()
# no example database (nothing written into the checkout), no deadline (runs vary in length), derandomized so that
# the suite is repeatable (a deeper random search: call the tests' inner functions with other settings)
# example counts: examples(n) is n in the ci profile (HYPOTHESIS_PROFILE=ci, the full suite) and n / 10 in dev
FUZZ = settings(deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def tiny_raw() -> dict:
    """short_raw() on a horizon of 0.05 s, dt 0.01, one iteration: a CLI run takes ~0.1 s."""
    raw = short_raw(horizon=0.05, dt=0.01, iterations=1, **{"reference.tf": 0.05})
    raw["disturbances"][0]["t"] = 0.02
    return raw


# values a mutation may put anywhere: numbers in and out of range, non-finite, expressions, wrong types
SCALARS = st.one_of(
    st.integers(-3, 5), st.floats(-10, 10), st.sampled_from([0, 1e-3, 1e9, -1e9, 1e300]),
    st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.none(),
    st.sampled_from(["pi/2", "-0.5*pi", "pi/", "abc", "", "shoulder", "elbow", "wrist", "two_link.urdf", "model",
                     "previous_step", "kappa", "paper", "quasi_static", "evaluation", "every", "iterations", "1e400"]),
    st.text(max_size=6),
)
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                       st.dictionaries(st.sampled_from(["a", "kind", "t", "C", "upsilon"]),
                                                                       inner, max_size=2)), max_leaves=6)


def _paths(node, prefix=()):
    """Every (container path, key) in the raw config."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((prefix, k))
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((prefix, i))
            out += _paths(v, prefix + (i,))
    return out


def _get(raw, path):
    for p in path:
        raw = raw[p]
    return raw


def mutate(data, raw: dict, max_mutations: int = 3) -> dict:
    raw = copy.deepcopy(raw)
    for _ in range(data.draw(st.integers(1, max_mutations), label="mutations")):
        paths = _paths(raw)
        if not paths:
            break
        parent_path, key = data.draw(st.sampled_from(paths), label="where")
        parent = _get(raw, parent_path)
        op = data.draw(st.sampled_from(["replace", "delete", "rename", "wrap", "unwrap", "add", "nest"]), label="op")
        if op == "replace":
            parent[key] = data.draw(VALUES, label="value")
        elif op == "delete":
            del parent[key]
        elif op == "rename" and isinstance(parent, dict):
            new = data.draw(st.sampled_from([str(key)[:-1], str(key) + "s", str(key).upper(), "x" + str(key)]), label="name")
            parent[new] = parent.pop(key)
        elif op == "wrap":
            parent[key] = [parent[key]]
        elif op == "unwrap" and isinstance(parent[key], list) and parent[key]:
            parent[key] = parent[key][0]
        elif op == "add" and isinstance(parent, dict):
            parent[data.draw(st.sampled_from(["extra", "epsilon", "stiffnes", "C", "yf"]), label="key")] = data.draw(VALUES)
        elif op == "nest":
            parent[key] = {"value": parent[key]}
    return raw


def check_load(path: Path, overrides=()) -> str:
    """load + build: an Experiment, or an IlcrunError of one line naming the file. Anything else fails the test."""
    try:
        Experiment(load_config(path, list(overrides)))
    except IlcrunError as exc:
        msg = str(exc)
        assert "\n" not in msg and msg.startswith(str(path)), msg
        return msg
    return ""


@settings(FUZZ, max_examples=examples(500))
@given(st.data())
def test_mutated_configs_load_or_fail_in_one_line(data):
    raw = mutate(data, short_raw(), max_mutations=4)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fz.yaml"
        p.write_text(yaml.safe_dump(raw, sort_keys=False, allow_unicode=True))
        check_load(p)


YAMLISH = st.lists(st.sampled_from(list("ab01 :-[]{},\n\t#&*!|>'\"%@`?.") + ["pi", "robot", "  ", "- ", ": ", "\x00"]),
                   max_size=40).map("".join)


@settings(FUZZ, max_examples=examples(300))
@given(st.one_of(st.text(max_size=80), YAMLISH,
                 st.builds(lambda cut, junk: yaml.safe_dump(short_raw(), sort_keys=False)[:cut] + junk,
                           st.integers(0, 1200), YAMLISH)))
def test_random_yaml_text_loads_or_fails_in_one_line(text):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fz.yaml"
        p.write_bytes(text.encode("utf-8", "surrogatepass"))
        check_load(p)


SET_VALUES = st.sampled_from(["1", "-0.5", "0", "pi/2", "[1, 2]", "[[1, 1]]", "{a: 1}", "true", "null", "abc", "[1",
                              ".nan", "1e9", "[shoulder]", "kappa", "quasi_static", "''"])


@settings(FUZZ, max_examples=examples(150))
@given(st.data())
def test_cli_run_exit_0_or_one_line_exit_2(data):
    raw = mutate(data, tiny_raw(), max_mutations=2) if data.draw(st.booleans(), label="mutate file") else tiny_raw()
    sets = []
    for _ in range(data.draw(st.integers(0, 2), label="n sets")):
        parent, key = data.draw(st.sampled_from(_paths(tiny_raw())), label="set path")
        path = ".".join(str(x) for x in parent + (key,))
        path = data.draw(st.sampled_from([path, path + ".x", path + "s", path.rsplit(".", 1)[0] + ".nope"]), label="set variant")
        sets += ["--set", f"{path}={data.draw(SET_VALUES, label='set value')}"]
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fz.yaml"
        p.write_text(yaml.safe_dump(raw, sort_keys=False, allow_unicode=True))
        out = Path(d) / "out.h5"
        r = runner.invoke(app, ["run", str(p), "-q", "-o", str(out), *sets])
        assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
        text = r.output.strip()
        assert "Traceback" not in text
        if r.exit_code == 0:
            assert out.exists() and text.startswith("") and "wrote" in text
        elif r.exit_code == 2:
            assert len(text.splitlines()) == 1 and text.startswith(f"error: {p}"), text
            assert not out.exists()
        else:  # a valid experiment that stops during the run (relative degree lost): one line, exit 1
            assert r.exit_code == 1 and len(text.splitlines()) == 1 and text.startswith("error: "), (r.exit_code, text)
