"""The paper's experiments (``paper``) and the judgement measurement (``judgement``), run by
``rice eval --experiment …``."""

from .frames import DEFAULT_METHODS, FOREGROUNDS, initial_segmentation, labelled_foreground
from .paper import EXPERIMENTS, markdown, run_experiments

__all__ = ["DEFAULT_METHODS", "EXPERIMENTS", "FOREGROUNDS", "initial_segmentation", "labelled_foreground", "markdown",
           "run_experiments"]
