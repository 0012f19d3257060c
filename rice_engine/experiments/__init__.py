"""The paper's experiments (``paper``) and the judgement measurement (``judgement``), run by
``rice eval --experiment …``."""

from .paper import (DEFAULT_METHODS, EXPERIMENTS, FOREGROUNDS, initial_segmentation, labelled_foreground, markdown,
                    run_experiments)

__all__ = ["DEFAULT_METHODS", "EXPERIMENTS", "FOREGROUNDS", "initial_segmentation", "labelled_foreground", "markdown",
           "run_experiments"]
