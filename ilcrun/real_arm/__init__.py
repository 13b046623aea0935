"""From simulation to a lab's own trial loop (``ilcrun learn``): the learner (:mod:`ilcrun.real_arm.learner`), the
feedback term as a real-time controller (:mod:`ilcrun.real_arm.controller`) and measured trials
(:mod:`ilcrun.real_arm.trial`)."""

from ilcrun.real_arm.controller import FeedbackController
from ilcrun.real_arm.learner import Learner
from ilcrun.real_arm.trial import MeasuredTrial, TrialError, read_trial_csv, read_trial_run, write_trial_csv

__all__ = ["FeedbackController", "Learner", "MeasuredTrial", "TrialError", "read_trial_csv", "read_trial_run",
           "write_trial_csv"]
