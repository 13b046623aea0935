"""The Q-filter's own numerics (ilcrun.law.qfilter) against scipy.signal as the independent reference: the
Butterworth design, lfilter / lfilter_zi, filtfilt with the default odd padding, the refusal of signals no longer
than the padding, the adjoint of QFilter (a dense transpose and <Q x, y> = <x, Q^T y>), and that a run does not
import scipy.signal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import cli_probe
from scipy import signal

from ilcrun.law import qfilter as qf
from ilcrun.law.mixed import QFilter

ROOT = Path(__file__).resolve().parents[1]


def _rel(x, ref):
    return float(np.max(np.abs(np.asarray(x) - ref)) / np.max(np.abs(ref)))


@pytest.mark.parametrize("order", range(1, 9))
def test_butterworth_design_equals_scipy_butter(order):
    """Orders 1..8, cut-offs from 1e-5 of the sampling rate to just below Nyquist, two sample times."""
    for dt in (1e-3, 5e-3):
        for ratio in (1e-5, 1e-4, 2e-3, 0.01, 0.1, 0.3, 0.45, 0.499):
            b, a = qf.butter(order, ratio / dt, dt)
            B, A = signal.butter(order, ratio / dt, fs=1.0 / dt)
            assert b.shape == B.shape and a.shape == A.shape
            assert np.max(np.abs(b - B) / np.abs(B)) < 1e-12, (dt, ratio)   # b is tiny for low cut-offs: per entry
            assert _rel(a, A) < 1e-12, (dt, ratio)


def test_butterworth_design_refuses_a_cut_off_outside_the_band_and_a_bad_order():
    for cutoff in (0.0, -1.0, 500.0, 600.0):
        with pytest.raises(ValueError, match="cut-off"):
            qf.butter(2, cutoff, 1e-3)
    with pytest.raises(ValueError, match="order"):
        qf.butter(0, 2.0, 1e-3)


# (order, cut-off / sampling rate): the Q-filters of the shipped configs (order 2, 1..20 Hz at 1 kHz, 2 Hz at 200 Hz)
# and higher orders where the (b, a) form is well conditioned. For order >= 5 at cut-offs below ~1 % of the sampling
# rate the recursion amplifies rounding by more than 1e6 in scipy and here alike (not a test of agreement).
FILTERS = [(1, 1e-3), (2, 1e-3), (2, 1.5e-3), (2, 2e-3), (2, 5e-3), (2, 0.01), (2, 0.02), (3, 0.01), (1, 0.45),
           (2, 0.45), (2, 0.499), (3, 0.2), (4, 0.05), (4, 0.45), (5, 0.2), (6, 0.2), (8, 0.2), (8, 0.3)]


@pytest.mark.parametrize("order, ratio", FILTERS)
def test_lfilter_and_its_steady_state_equal_scipy(order, ratio):
    rng = np.random.default_rng(order)
    b, a = signal.butter(order, 2 * ratio)
    np.testing.assert_allclose(qf.lfilter_zi(b, a), signal.lfilter_zi(b, a), rtol=1e-12, atol=0)
    for N in (1, order, 3 * (order + 1) + 1, 400):
        for shape in ((N,), (N, 3), (N, 2, 4)):
            x = rng.standard_normal(shape)
            zi = rng.standard_normal((order,) + shape[1:])
            assert _rel(qf.lfilter(b, a, x, zi), signal.lfilter(b, a, x, axis=0, zi=zi)[0]) < 1e-12, (N, shape)
            assert _rel(qf.lfilter(b, a, x), signal.lfilter(b, a, x, axis=0)) < 1e-12, (N, shape)
    # unnormalised coefficients (a_0 != 1) and a longer numerator than denominator
    x = rng.standard_normal((50, 2))
    assert _rel(qf.lfilter(3 * b, 3 * a, x), signal.lfilter(3 * b, 3 * a, x, axis=0)) < 1e-12
    bb = np.r_[b, 0.3]
    assert _rel(qf.lfilter(bb, a, x), signal.lfilter(bb, a, x, axis=0)) < 1e-12


@pytest.mark.parametrize("order, ratio", FILTERS)
def test_filtfilt_equals_scipy_filtfilt_with_its_default_odd_padding(order, ratio):
    rng = np.random.default_rng(10 + order)
    b, a = signal.butter(order, 2 * ratio)
    L = 3 * (order + 1)
    for N in (L + 1, L + 2, 2 * L + 3, 1001):
        for shape in ((N,), (N, 1), (N, 3), (N, 2, 4)):
            x = rng.standard_normal(shape) + np.linspace(0, 3, N).reshape((N,) + (1,) * (len(shape) - 1))
            y = qf.filtfilt(b, a, x)
            assert y.shape == x.shape
            assert _rel(y, signal.filtfilt(b, a, x, axis=0)) < 1e-12, (N, shape)


@pytest.mark.parametrize("order", [1, 2, 4])
def test_filtfilt_refuses_a_signal_no_longer_than_the_padding_as_scipy_does(order):
    b, a = signal.butter(order, 0.1)
    L = 3 * (order + 1)
    for N in (1, L - 1, L):
        x = np.ones((N, 2))
        with pytest.raises(ValueError, match="padlen"):
            signal.filtfilt(b, a, x, axis=0)
        with pytest.raises(ValueError, match=rf"has {N} samples along time.*more than padlen = .* = {L}"):
            qf.filtfilt(b, a, x)
        with pytest.raises(ValueError, match="padlen"):
            QFilter(order, 5.0)(x, 0.01)
    assert qf.filtfilt(b, a, np.ones((L + 1, 2))).shape == (L + 1, 2)


def test_qfilter_is_scipy_filtfilt_of_scipy_butter():
    rng = np.random.default_rng(3)
    for order, cutoff, dt, N in ((2, 2.0, 1e-3, 10001), (2, 8.0, 1e-3, 801), (3, 5.0, 5e-3, 41)):
        Q = QFilter(order, cutoff)
        x = rng.standard_normal((N, 2)).cumsum(axis=0)
        ref = signal.filtfilt(*signal.butter(order, cutoff, fs=1.0 / dt), x, axis=0)
        assert _rel(Q(x, dt), ref) < 1e-12


@pytest.mark.parametrize("order, cutoff, dt", [(1, 20.0, 1e-3), (2, 2.0, 1e-3), (2, 8.0, 1e-3), (4, 30.0, 1e-2)])
def test_qfilter_adjoint_is_the_transpose(order, cutoff, dt):
    """Q^T against the transpose of Q's dense matrix (Q applied to the unit vectors) at short N, down to padlen + 1,
    and the identity <Q x, y> = <x, Q^T y> on (N, m) and (N, m, B) arrays at long N."""
    Q = QFilter(order, cutoff)
    L = 3 * (order + 1)
    for N in (L + 1, L + 5, 60):
        M = Q(np.eye(N), dt)                              # column j = Q e_j
        MT = Q.adjoint(np.eye(N), dt)                     # column j = Q^T e_j
        np.testing.assert_allclose(MT, M.T, rtol=0, atol=1e-12 * np.max(np.abs(M)))
    rng = np.random.default_rng(order)
    for shape in ((3001, 2), (3001, 1, 5), (L + 1, 2, 3)):
        x, y = rng.standard_normal(shape), rng.standard_normal(shape)
        lhs, rhs = np.sum(Q(x, dt) * y), np.sum(x * Q.adjoint(y, dt))
        assert abs(lhs - rhs) <= 1e-12 * np.linalg.norm(Q(x, dt)) * np.linalg.norm(y)


# after the command: whether scipy.signal was imported and the Q-filter's design cache used
_REPORT = """
import ilcrun.law.mixed as mixed
probe = {"signal": "scipy.signal" in sys.modules, "filtered": mixed._iir.cache_info().currsize > 0}
"""


@pytest.mark.process
def test_a_run_with_a_q_filter_does_not_import_scipy_signal(tmp_path):
    """``ilcrun run configs/two_link.yaml`` (its 2 Hz Q-filter; 2 iterations) in a fresh interpreter: the filter was
    used (its design is in the cache) and scipy.signal was never imported."""
    got, proc = cli_probe(["run", ROOT / "configs" / "two_link.yaml", "-o", tmp_path / "out.h5", "--set",
                           "iterations=2"], tmp_path, _REPORT)
    assert got["code"] == 0, proc.stderr
    assert got["filtered"], "the run did not use the Q-filter"
    assert not got["signal"], "ilcrun run imported scipy.signal"
    assert (tmp_path / "out.h5").exists()


def test_dc_error_is_rounding_for_the_shipped_filter_and_huge_where_the_form_breaks():
    """Filtering a constant returns it (DC gain 1): to rounding for order 2 at 2 Hz, 1 kHz (the shipped configs), but
    not for order 8 there, whose rounded a(z) has a root outside the unit circle (checked with numpy's roots)."""
    from ilcrun.law import qfilter as Q

    assert Q.dc_error(2, 2.0, 1e-3, 10001) < 1e-10
    b, a = Q.butter(8, 2.0, 1e-3)
    assert np.abs(np.roots(a)).max() > 1.0  # the design's poles are inside; the rounded coefficients' are not
    assert Q.dc_error(8, 2.0, 1e-3, 10001) > 1.0


def test_a_qfilter_the_coefficient_form_cannot_compute_is_refused_naming_the_order_that_can(tmp_path):
    import yaml
    from conftest import short_raw
    from typer.testing import CliRunner

    from ilcrun.cli import app

    raw = short_raw()
    raw["controller"]["qfilter"] = {"order": 8, "cutoff": 2.0}
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    r = CliRunner().invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "r.h5")])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    out = " ".join(r.output.split())
    assert "controller.qfilter: order 8 at cutoff = 2 Hz" in out and "use order <= " in out, r.output
    n = int(out.split("use order <= ")[1].split()[0])
    from ilcrun.law import qfilter as Q

    dt, samples = float(raw["dt"]), int(round(float(raw["horizon"]) / float(raw["dt"]))) + 1
    assert Q.dc_error(n, 2.0, dt, samples) <= Q.DC_TOL < Q.dc_error(n + 1, 2.0, dt, samples)
    assert not (tmp_path / "r.h5").exists()
