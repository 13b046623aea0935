"""Compatibility name of :mod:`ilcrun.results.run_writer` (the run writer moved into the results package)."""

from .results.run_writer import *  # noqa: F401,F403
from .results.run_writer import (  # noqa: F401  (names the star import leaves out)
    _BROKEN,
    _ds,
    _text,
    _trial_pieces,
    check_space,
    check_target,
    copy_members,
    guard_space,
    is_enospc,
    prepare_folder,
    read_result,
    read_rollout,
    rollout_from_group,
    write_analysis_into,
    write_rollout_group,
)
