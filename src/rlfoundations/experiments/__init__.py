"""Experiments: many runs -> statistics and plots.

* ``sweep``: a grid of settings x seeds, run locally (processes) or on Ray, resumable.
* ``variance``: the lesson's exercise 2, REINFORCE with and without return normalization
  across many seeds, with honest statistics.
* ``gradient_probe``: the variance of policy-gradient estimators, measured at fixed
  parameters.

Their statistics (bootstrap confidence intervals, IQM, Welch and Mann-Whitney tests, the
spread of a sample of gradients) are in ``rlfoundations.stats``, shared with the RLHF part.
"""
