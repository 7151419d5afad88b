"""Performance benchmark of MVDT-SI (project issue 6): ``python experiments/bench.py [--quick] [args]``.

The code is the package :mod:`experiments.bench` (the folder ``experiments/bench/``; an import of
``experiments.bench`` finds the package, not this file): see its docstring for the sections, the
options and the timing rules.
"""

from experiments.bench.cli import main

if __name__ == "__main__":  # (a spawned tetra3rs worker imports this file as __mp_main__)
    main()
