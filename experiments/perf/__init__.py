"""Performance benchmark of MVDT-SI: everything measured side by side in ONE run.

    python experiments/bench.py --quick        # small config, ~1-3 minutes on a 2-core CPU
    python experiments/bench.py                # full run (<= ~15 minutes on a 2-core CPU)
    python experiments/bench.py --quick --out /tmp/bench   # tables/figures somewhere else

Sections (each writes rows of one tidy CSV, ``results/tables/perf.csv``, and a part of
``results/tables/perf.md``; figures go to ``results/figures/perf_*.png``):

1. **peer** -- identical sensor-protocol frames (1024 px, no false/missing stars, 0.5 px noise):
   MVDT-SI lambda=N maps/s against tetra3rs frames/s (one process per core, FOV given), repeats
   interleaved so that both see the same machine load; also improved mode, rows with other run options
   (``buckets=1``) and single-frame latency.
2. **paper** -- paper protocol, 12/16 deg, lambda=10 and N: time per map against the paper's.
3. **resources** -- compile time per shape (first call minus steady call), peak memory of a child
   process running one identification at batch 4096, database build time and bytes.
4. **limit** -- this machine's ceiling (float32 matmul FLOP/s, array-copy bytes/s), FLOPs and bytes
   per map for every stage (analytic, from the shapes, and from XLA's cost analysis), the time of
   every stage (the public per-map stages of :mod:`mvdt_jax.mvdt`, each jitted alone) and the achieved
   fraction.
5. **scaling** -- maps/s against batch size, n_max and lambda (+ figures).
6. **devices** -- the batch sharded over all devices (on a CPU: forced host devices, in a child).
7. **cascade** -- the improved-mode cascade (:class:`mvdt_jax.Cascade`) against improved mode λ=N on
   the same sensor frames (12/16 deg, clean and σ=φ=2): label agreement, success, wrong-ID, maps/s, the
   maps each stage decides and a stage profile; also ``tables/cascade.md``
   (``python experiments/bench.py --only cascade`` writes only that table).

Timing rules: every time is a median of repeats after compilation, with ``jax.block_until_ready``
before the clock is read; the machine may be shared and noisy, so comparisons are ratios measured in
the same run, and the load average is recorded. Nothing here asserts a timing.

Every MVDT-SI number goes through the public call, ``mj.solve(identifier, db, xy, valid, camera=...)``,
so the bench measures whatever the imported ``mvdt_jax`` is (a ``PYTHONPATH`` copy wins over the
checkout, as in ``experiments/sweep.py``); the stage profile calls the library's own per-map stages, so a
change to them shows there too.

Layout: one module per section (:mod:`.peer`, :mod:`.paper`, :mod:`.resources`, :mod:`.limit`,
:mod:`.scaling`, :mod:`.devices`, :mod:`.cascade`), on :mod:`.config` (configuration, result rows,
formatting) and :mod:`.machine` (environment, :func:`measure`, :class:`Bench`); :mod:`.child` runs the
child processes, :mod:`.figures` draws, :mod:`.cli` runs the sections and writes the outputs.
``experiments/bench.py`` is the one command (the package has no ``__main__``). Nothing here imports
jax at import time: ``--host-devices`` must set ``XLA_FLAGS`` before jax is imported.
"""

from .cascade import section_cascade
from .cli import SECTIONS, config_from_args, main, parse_args, run, summary, write_outputs
from .config import CSV_FIELDS, PAPER_DB_BYTES, PAPER_TIME_S, ROOT, TARGETS, BenchConfig, Results, _fmt
from .devices import section_devices
from .limit import analytic_counts, ceiling, section_limit, stage_functions
from .machine import Bench, machine_info, measure
from .paper import section_paper
from .peer import Tetra3, section_peer
from .resources import section_resources
from .scaling import section_scaling

__all__ = [
    "Bench",
    "BenchConfig",
    "CSV_FIELDS",
    "PAPER_DB_BYTES",
    "PAPER_TIME_S",
    "ROOT",
    "Results",
    "SECTIONS",
    "TARGETS",
    "Tetra3",
    "_fmt",
    "analytic_counts",
    "ceiling",
    "config_from_args",
    "machine_info",
    "main",
    "measure",
    "parse_args",
    "run",
    "section_cascade",
    "section_devices",
    "section_limit",
    "section_paper",
    "section_peer",
    "section_resources",
    "section_scaling",
    "stage_functions",
    "summary",
    "write_outputs",
]
