"""How much a config may ask to simulate: the bounds on steps, samples and total work, and the work check.

Work is counted in simulated samples. One run costs

    run_work = (iterations + evaluation) x (horizon / dt + 1)

samples (each learning iteration and the optional evaluation rollout is one rollout of horizon / dt steps plus the
initial sample); a sweep sums it over its points, each counted as at least :data:`MIN_POINT_WORK`. A command whose
work exceeds :data:`MAX_WORK` (or the ``--max-work`` bound) is refused up front with one line.
"""

from __future__ import annotations

from typing import Protocol

from ilcrun.errors import ConfigError


class _Sized(Protocol):
    """What the work of a run depends on (an :class:`ilcrun.config.schema.ExperimentConfig`)."""

    @property
    def iterations(self) -> int: ...

    @property
    def evaluation(self) -> bool: ...

    @property
    def n_steps(self) -> int: ...

#: a periodic point-to-point move spans at least this many steps; sines: harmonics x samples at most this
MIN_MOVE_SAMPLES = 10
MAX_SINE_TERMS = 5e7
#: at most this many RK4 steps per rollout (every rollout's arrays are kept in memory and in the file)
MAX_STEPS = 10_000_000
#: default bound on the total work of one command, in simulated samples: rollouts x samples per rollout, summed over
#: the points of a sweep (`--max-work` raises it). 1e8 samples take about 50 minutes of a single run at 30 us per
#: step, and the arrays of a run of that size fill over 10 GB.
MAX_WORK = 100_000_000
#: every sweep point counts at least this many samples of work (validating a point and its stability report cost
#: about as much as simulating that many samples), so that a grid of millions of tiny points is refused up front
MIN_POINT_WORK = 1_000


#: default bound on the arrays a run keeps in memory (every rollout of the run, :func:`rollout_bytes_per_sample`):
#: the sample bound alone let a 20000-trial run of the two-link arm (4e7 samples, under MAX_WORK) hold 5.5 GB and
#: write over 7 GB; an explicit ``--max-work`` lifts it (the user has sized the run)
MAX_RUN_BYTES = 4e9


def rollout_bytes_per_sample(n: int, m: int, p: int) -> int:
    """Bytes of one sample of a rollout as a run keeps and stores it (float64): q, q', q'' (3n); u, u_ff, u_fb, the
    composite errors e, e_fb (5m); y and y_d with two derivatives (6p); D and D_plant (2 m^2); t (1)."""
    return 8 * (3 * n + 5 * m + 6 * p + 2 * m * m + 1)


def check_memory(work: float, n: int, m: int, p: int, max_work: float | None, source: str, what: str) -> None:
    """One ConfigError line when ``work`` samples of rollouts of an arm with n joints, m inputs and p outputs keep
    more than :data:`MAX_RUN_BYTES` of arrays (only with the default bound: ``max_work`` None)."""
    if max_work is not None:
        return
    need = work * rollout_bytes_per_sample(n, m, p)
    if need > MAX_RUN_BYTES:
        raise ConfigError(f"{source}: {what} = {work:.3g} simulated samples of {n} joints, {m} inputs, {p} outputs "
                          f"keep about {need / 1e9:.3g} GB of arrays in memory (and up to as much in the result "
                          f"file); at most {MAX_RUN_BYTES / 1e9:g} GB by default: fewer iterations or a coarser dt, "
                          "or give --max-work N to run it anyway")


def run_work(cfg: _Sized) -> int:
    """Simulated samples of one run: (learning iterations + evaluation) x (horizon / dt + 1)."""
    return (cfg.iterations + int(cfg.evaluation)) * (cfg.n_steps + 1)


def check_work(work: float, max_work: float | None, source: str, what: str) -> None:
    """One ConfigError line when ``work`` simulated samples exceed the bound (default :data:`MAX_WORK`)."""
    bound = MAX_WORK if max_work is None else max_work
    if work > bound:
        raise ConfigError(f"{source}: {what} = {work:.3g} simulated samples; at most {bound:.3g} "
                          f"(raise the bound with --max-work N)")
