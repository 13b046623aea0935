"""HDF5 round trip and the no-overwrite rule."""

import json

import h5py
import numpy as np
import pytest
from conftest import short_raw

from ilcrun.config import config_from_dict
from ilcrun.errors import OutputExistsError
from ilcrun.experiment.experiment import Experiment
from ilcrun.results.readers import read_result
from ilcrun.results.run_writer import ResultWriter


def _run(path, force=False, **changes):
    exp = Experiment(config_from_dict(short_raw(**changes)))
    with ResultWriter(path, force=force) as w:
        w.write_header(exp.problem, exp.provenance)
        res = exp.run(lambda kind, j, ro: w.write_iteration(j, ro) if kind == "iteration" else w.write_rollout("evaluation", ro))
        w.finish(res)
    return exp, res


def test_round_trip(tmp_path):
    path = tmp_path / "r.h5"
    exp, res = _run(path)
    data = read_result(path)
    a = data["attrs"]
    assert a["status"] == "complete" and a["schema_version"] == 3 and "pinocchio_version" in a and "created_utc" in a
    assert len(data["iterations"]) == 3
    for ro, it in zip(res.iterations, data["iterations"]):
        for key in ("t", "q", "dq", "ddq", "u", "u_ff", "u_fb", "y", "e"):
            np.testing.assert_array_equal(getattr(ro, key), it[key])
        assert it["rms"] == ro.rms
    np.testing.assert_array_equal(data["summary"]["rms"], res.rms)
    np.testing.assert_array_equal(data["evaluation"]["q"], res.evaluation.q)
    np.testing.assert_array_equal(data["reference"]["y_d"], exp.y_d)
    N = exp.N
    assert data["iterations"][0]["q"].shape == (N, 2) and data["iterations"][0]["y"].shape == (N, 1, 3)
    assert data["model"]["S"].shape == (2, 1) and data["model"]["C"].shape == (1, 2)
    assert "<robot" in data["model"]["urdf"].decode()
    assert json.loads(json.dumps(data["config_resolved"]))["controller"]["epsilon"] == 0.9
    with h5py.File(path) as f:
        assert f["iterations/0000"].attrs["diverged"] == False  # noqa: E712
        assert f["iterations/0002/q"].compression == "gzip"
    assert not list(tmp_path.glob(".*.tmp"))


def test_refuses_to_overwrite(tmp_path):
    path = tmp_path / "r.h5"
    path.write_bytes(b"precious")
    with pytest.raises(OutputExistsError, match="--force"):
        ResultWriter(path)
    assert path.read_bytes() == b"precious"
    _run(path, force=True)
    assert read_result(path)["attrs"]["status"] == "complete"


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_failed_run_leaves_existing_file_untouched_even_with_force(tmp_path, exc):
    path = tmp_path / "r.h5"
    _run(path)
    before = path.read_bytes()
    exp = Experiment(config_from_dict(short_raw()))
    w = ResultWriter(path, force=True)
    with pytest.raises(type(exc)):
        with w:
            w.write_header(exp.problem, exp.provenance)
            w.write_iteration(0, exp.simulate(exp.initial_feedforward(), [], "it"))
            raise exc
    assert path.read_bytes() == before
    kept = read_result(w.final_path)
    assert w.final_path == w.tmp and kept["attrs"]["status"] == "incomplete" and len(kept["iterations"]) == 1


def test_failed_run_without_existing_file_is_put_in_place(tmp_path):
    path = tmp_path / "new.h5"
    exp = Experiment(config_from_dict(short_raw()))
    with pytest.raises(KeyboardInterrupt):
        with ResultWriter(path) as w:
            w.write_header(exp.problem, exp.provenance)
            raise KeyboardInterrupt
    data = read_result(path)
    assert data["attrs"]["status"] == "incomplete" and data["attrs"]["message"] == "interrupted"


def test_diverged_run_is_saved(tmp_path):
    path = tmp_path / "d.h5"
    _, res = _run(path, **{"controller.feedback.scale": 1.0, "dt": 0.001, "divergence.q_max": 1.4, "safety.enabled": False})
    data = read_result(path)
    assert data["attrs"]["status"] == "diverged" and "iteration 0" in data["attrs"]["message"]
    assert len(data["iterations"]) == 1 and data["iterations"][0]["diverged"]


def test_every_piece_is_on_the_disk_before_its_name_and_the_result_before_its_placement(tmp_path, monkeypatch):
    """The order the durability promise rests on (docs/explanation/durability.md, what each fsync is for): each piece
    is fsynced under its temporary name before it is renamed (a power loss never leaves a named piece without its
    data), the header's rename is made durable by a folder fsync, and the assembled result is fsynced before it is
    linked to its name, the folder after that."""
    import os

    from ilcrun.results import durable

    log: list[tuple[str, str, str]] = []
    real_fsync, real_rename, real_link = durable.fsync_path, os.rename, os.link

    def fsync_path(p):
        log.append(("fsync", os.path.basename(os.path.abspath(p)), ""))
        real_fsync(p)

    def rename(a, b, *k, **kw):
        log.append(("rename", os.path.basename(a), os.path.basename(b)))
        return real_rename(a, b, *k, **kw)

    def link(a, b, *k, **kw):
        log.append(("link", os.path.basename(a), os.path.basename(b)))
        return real_link(a, b, *k, **kw)

    monkeypatch.setattr(durable, "fsync_path", fsync_path)
    monkeypatch.setattr(os, "rename", rename)
    monkeypatch.setattr(os, "link", link)
    _run(tmp_path / "r.h5")
    monkeypatch.undo()

    def at(entry):
        assert entry in log, (entry, log)
        return log.index(entry)

    run_dir = next(n for op, n, _ in log if op == "fsync" and n.endswith(".run"))
    pieces = [f"iter_{j:04d}.h5" for j in range(3)] + ["evaluation.h5", "header.h5"]
    for name in pieces:
        assert at(("fsync", f".{name}.tmp", "")) < at(("rename", f".{name}.tmp", name)), name
    renamed = at(("rename", ".header.h5.tmp", "header.h5"))
    assert any(op == "fsync" and n == run_dir for op, n, _ in log[renamed:]), "the header's rename made durable"
    tmp = next(a for op, a, b in log if op == "link" and b == "r.h5")
    placed = at(("link", tmp, "r.h5"))
    assert at(("fsync", tmp, "")) < placed
    assert any(op == "fsync" and n == tmp_path.name for op, n, _ in log[placed:]), "the placement made durable"
