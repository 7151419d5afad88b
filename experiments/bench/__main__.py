"""``python -m experiments.bench [args]``: the same as ``python experiments/bench.py [args]``."""

from experiments.bench.cli import main

if __name__ == "__main__":  # (a spawned tetra3rs worker imports this module as __mp_main__)
    main()
