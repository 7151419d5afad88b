# mvdt-jax comparison (experiments/compare.py): algorithms x protocol x FOV x (sigma, phi) on the
# same simulated maps. One record per (algorithm, protocol, fov, sigma, phi) under records_dir.
#   python experiments/compare.py                                   # the committed run (results/README.md)
#   python experiments/compare.py algorithms=[gmv,pyramid] fovs=[12] n_maps=100
# Baselines are given the true plate scale (paper: scale; sensor: focal length); MVDT-SI is not.
# Peers (tetra3rs, cedar-solve) run on pixel frames (sensor, camera) and are skipped when not installed.
# The camera protocol has its own FOV (the camera's) and (depth, limit) cells, always of Hipparcos:
#   python experiments/compare.py protocols=[camera] algorithms=[gmv,pyramid,tetra3rs,cedar]
defaults:
  - compare_schema      # experiments/schema.py: the type and allowed values of every key
  - _self_
  - camera: generic      # mvdt_jax/data/camera/: protocols=[camera] only
  - override hydra/launcher: joblib_serial

algorithms: [mvdt_faithful, mvdt_improved, gmv, pyramid, stod, siss, tetra3rs, cedar]
protocols: [paper, sensor]   # and camera (mvdt_jax/data/camera/, the cells below)
fovs: [12, 16]
# (sigma false, phi missing) cells: the Fig. 9 axes (0..4)
cells: [[0, 0], [1, 0], [2, 0], [4, 0], [0, 1], [0, 2], [0, 4]]
# protocol=camera cells: guide catalog depth (Hipparcos V) x the camera's 50 % detection limit (as grid=depth)
depths: [5.5, 6.0, 6.5, 7.0, 7.5, 8.0]
limits: [6.0, 6.5, 7.0, 7.5, 8.0]
sky_mag: 9.0               # protocol=camera: the sky the camera sees, Hipparcos to this V
n_maps: 200                # maps per cell (every algorithm sees the same maps; 1000 is the paper-size run)
n_maps_for: {cedar: 100}   # per-algorithm override: the first n maps of the cell (cedar-solve is Python)
batch_size: 250            # maps per identify call
latency_repeats: 5         # single-map calls (after one warm-up) on the clean cell; 0 = skip
peer_orders: [random, brightest]
catalog: contest2019       # paper and sensor protocols (camera: Hipparcos to V <= each depth)
compilation_cache: auto    # JAX's persistent compilation cache: auto ($MVDT_JAX_CACHE_DIR or ~/.cache/mvdt_jax/xla), a folder, or null
seed: 0                    # cell (sigma, phi) maps: fold_in(fold_in(PRNGKey(seed), sigma), phi) (as the sweep)
force: false
report_only: false         # true: only rewrite the compare tables and figure from records
report: true               # rewrite compare tables/figure and the report's tables at the end
progress: true
results_dir: results
records_dir: ${results_dir}/records/compare

hydra:
  searchpath:  # the camera presets are package data (mvdt_jax/data/camera/)
    - pkg://mvdt_jax.data
  run:
    dir: outputs/compare/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/compare/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:
    loggers:
      jax: {level: WARNING}
      matplotlib: {level: WARNING}
