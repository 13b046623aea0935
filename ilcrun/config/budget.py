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


def run_work(cfg: _Sized) -> int:
    """Simulated samples of one run: (learning iterations + evaluation) x (horizon / dt + 1)."""
    return (cfg.iterations + int(cfg.evaluation)) * (cfg.n_steps + 1)


def check_work(work: float, max_work: float | None, source: str, what: str) -> None:
    """One ConfigError line when ``work`` simulated samples exceed the bound (default :data:`MAX_WORK`)."""
    bound = MAX_WORK if max_work is None else max_work
    if work > bound:
        raise ConfigError(f"{source}: {what} = {work:.3g} simulated samples; at most {bound:.3g} "
                          f"(raise the bound with --max-work N)")
