"""A/B tools for performance work: two versions of the library side by side.

- :mod:`experiments.ab.labels`: label drift ("labels unchanged?"): ``run`` saves the labels of 16
  configurations from whichever ``mvdt_jax`` is imported, ``compare`` diffs two saved files;
- :mod:`experiments.ab.timing`: interleaved A/B timing of two checkouts in one process.

Run them as scripts (``python experiments/ab/labels.py ...``, ``python experiments/ab/timing.py ...``)
or as modules (``python -m experiments.ab.labels ...``); to run ``labels`` on an old checkout, use the
script form with ``PYTHONPATH`` (see :mod:`experiments.ab.labels`). The package's modules are not named
after standard-library ones (``timing``, not ``time``): a script's folder comes first on ``sys.path``.
"""
