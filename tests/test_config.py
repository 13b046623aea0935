"""Config validation: one clear line per mistake (file, field, value, what is allowed)."""

import pytest
import yaml
from conftest import ROOT, short_raw

from ilcrun.config import load_config
from ilcrun.errors import ConfigError


def _write(tmp_path, raw, name="c.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw, sort_keys=False) if not isinstance(raw, str) else raw)
    return p


def test_paper_config_loads_with_paper_numbers():
    lc = load_config(ROOT / "configs" / "two_link_literal.yaml")
    c = lc.config
    assert c.controller.epsilon == 0.9 and c.controller.kappa == 2.0 and c.iterations == 10
    assert c.controller.feedback.upsilon == [20, 10, 1] and c.controller.feedforward.upsilon == [10, 1, 1]
    assert abs(c.reference.yf[0] - 3.141592653589793 / 2) < 1e-15 and c.reference.tf == 3.0
    assert c.horizon == 10.0 and c.dt == 0.001 and c.n_steps == 10000
    assert c.disturbances[0].t == 6.0 and c.disturbances[0].delta == [0.8]


@pytest.mark.parametrize("mutate,pattern", [
    (lambda r: r["controller"].__setitem__("epsilon", 1.5), r"controller\.epsilon = 1\.5: must be in the open interval \(0, 1\)"),
    (lambda r: r["controller"].__setitem__("epsilonn", 0.5), r"controller\.epsilonn: unknown key; did you mean 'epsilon'\?"),
    (lambda r: r["robot"].__setitem__("damping", [-0.1, 0.1]), r"robot\.damping = \[-0\.1, 0\.1\]: must be >= 0"),
    (lambda r: r.__setitem__("dt", 0.003), r"dt = 0\.003 does not divide horizon = 2"),
    (lambda r: r.__setitem__("dt", 0), r"dt = 0: Input should be greater than 0"),
    (lambda r: r["reference"].__setitem__("tf", 5.0), r"reference\.tf = 5 is longer than horizon = 2"),
    (lambda r: r["reference"].__setitem__("yf", ["pi/"]), r"reference\.yf\.0 = 'pi/': .*not a number"),
    (lambda r: r.__setitem__("iterations", "many"), r"iterations = 'many': Input should be a valid integer"),
    (lambda r: r.pop("controller"), r"controller: required field is missing"),
])
def test_bad_values_give_one_line(tmp_path, mutate, pattern):
    raw = short_raw()
    mutate(raw)
    p = _write(tmp_path, raw)
    with pytest.raises(ConfigError, match=pattern) as ei:
        load_config(p)
    msg = str(ei.value)
    assert msg.startswith(str(p)) and "\n" not in msg


def test_yaml_syntax_error_has_line_and_column(tmp_path):
    p = _write(tmp_path, "robot:\n  urdf: [a, b\nhorizon: 2\n")
    with pytest.raises(ConfigError, match=r"YAML syntax error at line \d+, column \d+"):
        load_config(p)


def test_yaml_tags_are_not_constructed(tmp_path):
    p = _write(tmp_path, "horizon: !!python/object/apply:os.system ['echo pwned']\n")
    with pytest.raises(ConfigError, match="YAML"):
        load_config(p)


def test_overrides_apply_and_validate(tmp_path):
    p = _write(tmp_path, short_raw())
    lc = load_config(p, ["controller.epsilon=0.5", "controller.feedback.upsilon.0=5", "reference.yf=[pi/4]"])
    assert lc.config.controller.epsilon == 0.5
    assert lc.config.controller.feedback.upsilon[0] == 5
    assert abs(lc.config.reference.yf[0] - 0.7853981633974483) < 1e-15
    with pytest.raises(ConfigError, match=r"controller\.epsilon = 2: must be in"):
        load_config(p, ["controller.epsilon=2"])
    with pytest.raises(ConfigError, match=r"index 7 out of range"):
        load_config(p, ["controller.feedback.upsilon.7=5"])
    with pytest.raises(ConfigError, match=r"expected key.path=value"):
        load_config(p, ["controller.epsilon"])
    with pytest.raises(ConfigError, match=r"controller\.feedbak: unknown key; did you mean 'feedback'"):
        load_config(p, ["controller.feedbak.scale=1"])


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "nope.yaml")
