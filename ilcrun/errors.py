"""Exceptions that the CLI turns into one clear line and a non-zero exit."""


class IlcrunError(Exception):
    """Base class: the message is a complete, one-line explanation for the user.

    ``hard``: a write failed for want of space; the CLI then ends the process at once (closing the HDF5 file would
    write again)."""

    hard: bool = False


class ConfigError(IlcrunError):
    """A config, sweep or override is invalid (the message names file, field, value, what is allowed)."""


class ModelError(IlcrunError):
    """The robot model cannot be built (URDF missing, unparsable, joint names, shapes)."""


class RelativeDegreeError(IlcrunError):
    """The decoupling matrix D(x) became singular or ill-conditioned along a rollout (Assumption 1 fails)."""


class SafetyError(IlcrunError):
    """A trial left the safety envelope (``safety:``): a verdict on the law, not bad input (exit 1); the message names
    the trial, the joint, the time, the value and the limit."""


class OutputExistsError(IlcrunError):
    """The result file exists and --force was not given."""


class EquilibriumError(IlcrunError):
    """No static equilibrium reaching y_f was found."""


class VerdictError(IlcrunError):
    """No law of the configured kind can solve the problem (a structural or physical impossibility, e.g. no feedback
    gain within kappa stabilises the final equilibrium): a verdict with its cause, exit 1, not bad input.

    ``problem``: the problem it concerns (its diagnosis is printed with the verdict), or None; ``table``: rows
    ``(feedback scale, stable, ||K - K_fb||)`` of the search that failed, or None."""

    def __init__(self, message: str, problem=None, table=None):
        super().__init__(message)
        self.problem = problem
        self.table = table
