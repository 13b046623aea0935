"""One stored rollout as plain data: :class:`RolloutData`, the one type the readers, the report and (later) the
simulation core share.

This module imports numpy alone (no h5py, no other ilcrun package), so that any layer can use it without an upward
import.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: the arrays of one rollout (a learning trial or the evaluation), always present
ROLLOUT_KEYS = ("t", "q", "dq", "ddq", "u", "u_ff", "u_fb", "y", "e", "e_fb", "D")
#: arrays of a rollout present only with model error (D_plant) or measurement noise (noise)
ROLLOUT_OPTIONAL = ("D_plant", "noise")


@dataclass
class RolloutData:
    """One stored rollout (a learning trial, ``j`` its index, or the evaluation, ``j = None``).

    Its arrays are attributes by name (``ro.t``, ``ro.u_ff``, ...); an array of :data:`ROLLOUT_KEYS` or
    :data:`ROLLOUT_OPTIONAL` that was not read (missing or unreadable) is ``None``."""

    j: int | None
    arrays: dict[str, np.ndarray]
    rms: float
    diverged: bool
    diverged_at: float            # NaN when it did not diverge
    reason: str
    disturbances: list = field(default_factory=list)

    def __getattr__(self, key: str) -> np.ndarray:
        arrays = self.__dict__.get("arrays", {})
        if key in arrays:
            return arrays[key]
        if key in ROLLOUT_KEYS or key in ROLLOUT_OPTIONAL:
            return None  # type: ignore[return-value]  # an optional array this rollout has not
        raise AttributeError(key)

    @property
    def index(self) -> int | None:
        """The learning trial's index (``None`` for the evaluation rollout)."""
        return self.j

    @property
    def label(self) -> str:
        return "evaluation" if self.j is None else f"trial j = {self.j}"

    @property
    def y0(self) -> np.ndarray | None:
        """The output itself (``y[:, :, 0]``), without its derivatives."""
        if self.y is None:
            return None
        y = np.asarray(self.y, float)
        return y[:, :, 0] if y.ndim == 3 else y.reshape(len(y), -1)
