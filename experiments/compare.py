"""Hydra comparison: MVDT-SI (faithful, improved), the in-project baselines and the external peers
on the same simulated maps.

    python experiments/compare.py                                     # conf/compare.yaml defaults
    python experiments/compare.py algorithms=[gmv,pyramid] fovs=[12] protocols=[paper] n_maps=100
    python experiments/compare.py protocols=[camera] algorithms=[gmv,pyramid,tetra3rs]
    python experiments/compare.py report_only=true                    # tables/figure from records

Grid: algorithms x protocol (paper, sensor) x FOV x (sigma, phi) cells, and the camera protocol's
(depth, limit) cells: the grid runner (:mod:`experiments.grid`) with one job per identifier (a peer: per
centroid order), from ``conf/compare.yaml`` (schema: :class:`experiments.schema.CompareConfig`). Every
algorithm of a cell sees the same maps, the sweep's. The baselines (GMV, Pyramid, STOD, SISS) are given
the true plate scale (paper protocol: each map's scale; sensor: the focal length in pixels); MVDT-SI is
not (``scale_given`` in every record). The peers (tetra3rs, cedar-solve) need pixel frames with a known
FOV and run on the sensor and camera protocols only, once with the centroids in the frame's random order
and no brightness, once brightest first; a peer that is not installed is skipped with a log line.

One record per cell (``experiment="compare"``) under ``records_dir``; a re-run skips finished cells
unless ``force=true``. Timings: ``time_per_map_s`` = median batch / batch size (MVDT-SI) or the cell's
call / maps (baselines, peers; cedar-solve: its subprocess start and database load amortised over the
batch), after a warm-up call that compiles (``compile_s``: warm-up minus its steady share);
``latency_s`` = median of ``latency_repeats`` single-map calls on the clean cell, a peer's own median
solve time.

Outputs (:func:`write_outputs`; also run by ``experiments/report.py``):
``tables/compare_fov<F>.md``, ``tables/compare.csv`` and ``figures/compare_false_missing.png``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from experiments import grid, schema
from experiments.compare_tables import write_outputs
from experiments.grid import ConfigError, GridError  # noqa: F401  (the command's errors)

CONF_DIR = schema.CONF_DIR
CONFIG_NAME = "compare"
ALGORITHMS = schema.COMPARE_ALGORITHMS
CompareError = ConfigError


def validate(cfg: DictConfig) -> grid.Run:
    """The run of a composed comparison config; :class:`ConfigError` (one line) on the first bad value."""
    return schema.to_run(CONFIG_NAME, cfg)


def run_compare(cfg: DictConfig) -> list[dict]:
    """Every cell of ``cfg`` (finished ones skipped unless ``force``), then the report; the records."""
    return grid.run_grid(validate(cfg))


def _report_only(run: grid.Run) -> list:
    for p in write_outputs(run.results_dir):
        print(p)
    return []


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    schema.run_job(CONFIG_NAME, cfg, _report_only if cfg.get("report_only", False) else None)


def cli(argv=None) -> None:
    schema.main(CONFIG_NAME, main, argv)


if __name__ == "__main__":
    cli()
