"""Analysis of runs: the thesis's chapter-5 measurements, figures and report, and sweeps.

* :mod:`~mbexplore.analysis.evaluate`: checkpoint returns planning without exploration (``evaluation.csv``);
* :mod:`~mbexplore.analysis.uncertainty`: eq. 3.4 of every checkpoint on fixed random-policy data
  (``checkpoint_uncertainty.csv``);
* :mod:`~mbexplore.analysis.sweep`: grids of runs, one local process per run or Ray, resumable;
* :mod:`~mbexplore.analysis.plots` and :mod:`~mbexplore.analysis.report`: figures and the HTML report;
* :mod:`~mbexplore.analysis.reference`: the thesis's own runs to compare with;
* :mod:`~mbexplore.analysis.commands`: the ``mbexplore`` subcommands.

Everything reads and writes run directories (:mod:`mbexplore.analysis.runs`).
"""
