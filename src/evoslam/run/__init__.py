"""Running a log: the checks before any work and the run step by step
(:mod:`evoslam.run.steps`), the ground truth and the metrics against it
(:mod:`evoslam.run.truth`), and the results folder's files (:mod:`evoslam.run.write`)."""
