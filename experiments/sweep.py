"""Hydra sweep: evaluate one identifier over a grid of (sigma false stars, phi missing stars) cells, or
the camera protocol's (catalog depth, detection limit) cells.

    python experiments/sweep.py fov=16 lambda=N              # Table 3 block (sigma, phi in 0..2) at 16 deg
    python experiments/sweep.py -m fov=12,16 lambda=N,10     # four runs through the joblib launcher
    python experiments/sweep.py fov=16 grid=fig9             # Fig. 9 curves: sigma 0..5 | phi 0..5
    python experiments/sweep.py algorithm=svst grid=clean    # SVST-SI row of Table 1
    python experiments/sweep.py protocol=camera catalog=hipparcos grid=depth camera=esa_tetra3

One run = one (fov, lambda, mode, algorithm, catalog, protocol): a comparison of one identifier, run by
the grid runner (:mod:`experiments.grid`) from ``conf/config.yaml`` (schema:
:class:`experiments.schema.SweepConfig`). Every cell writes one record under ``records_dir``; a re-run
skips finished cells unless ``force=true``; the run ends by regenerating the tables and figures from
every saved record. A bad value stops the program with one line on stderr, exit status 2.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from experiments import grid, schema
from experiments.grid import ConfigError, GridError, grid_cells  # noqa: F401  (the command's errors)

CONF_DIR = schema.CONF_DIR
CONFIG_NAME = "config"
SweepError = GridError


def validate(cfg: DictConfig) -> grid.Run:
    """The run of a composed sweep config; :class:`ConfigError` (one line) on the first bad value."""
    return schema.to_run(CONFIG_NAME, cfg)


def run_sweep(cfg: DictConfig) -> list[dict]:
    """Every cell of ``cfg`` (finished ones skipped unless ``force``), then the report; the records."""
    return grid.run_grid(validate(cfg))


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    schema.run_job(CONFIG_NAME, cfg)


def cli(argv=None) -> None:
    schema.main(CONFIG_NAME, main, argv)


if __name__ == "__main__":
    cli()
