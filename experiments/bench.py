"""Performance benchmark of MVDT-SI: ``python experiments/bench.py [--quick] [args]`` (the one command).

The code is the package :mod:`experiments.perf` (the folder ``experiments/perf/``, named after its
outputs ``perf.md`` and ``perf.csv``): see its docstring for the sections, the options and the timing
rules.
"""

from experiments.perf.cli import main

if __name__ == "__main__":  # (a spawned tetra3rs worker imports this file as __mp_main__)
    main()
