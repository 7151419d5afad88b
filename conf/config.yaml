# mvdt-jax sweep (experiments/sweep.py). One run = one (fov, lambda, mode, algorithm, catalog,
# protocol) and a grid of (sigma, phi) cells; every cell writes one record under records_dir.
#   python experiments/sweep.py fov=16 lambda=N               # Table 3 block at 16 deg + report
#   python experiments/sweep.py -m fov=12,16 lambda=N,10      # 4 runs via the joblib launcher
#   python experiments/sweep.py fov=16 grid=fig9              # Fig. 9 curves (sigma 0..5 | phi 0..5)
# Groups listed after _self_ override the values below; the command line overrides everything.
defaults:
  - sweep_schema      # experiments/schema.py: the type and allowed values of every key
  - _self_
  - catalog: contest2019
  - algorithm: mvdt
  - grid: table3
  - camera: generic      # mvdt_jax/data/camera/: used by protocol=camera only
  - override hydra/launcher: joblib_serial   # conf/hydra/launcher/: joblib, n_jobs=1

fov: 12              # square field side in degrees (> 0); the paper uses 12 and 16 (20 for real maps)
lambda: N            # reference stars per map: an integer >= 1, or N (every star)
mode: faithful       # faithful | improved
protocol: paper      # paper | sensor (docs/ALGORITHM.md §5) | camera (mvdt_jax/data/camera/, grid=depth)
sky_mag: 9.0         # protocol=camera: the sky the camera sees, Hipparcos to this V
n_maps: 1000         # simulated maps per cell
batch_size: 250      # maps per identify call (fixed shape: one compilation per run)
seed: 0              # cell (sigma, phi) uses fold_in(fold_in(PRNGKey(seed), sigma), phi)
n_max: null          # point capacity per map; null = database capacity + max(sigma of the grid)
force: false         # true: recompute cells whose record already exists
report: true         # regenerate results tables and figures at the end
progress: true       # tqdm progress bar over cells
results_dir: results                         # relative paths are taken from the repository root
records_dir: ${results_dir}/records/sweep    # one JSON record per cell
compilation_cache: auto  # JAX's persistent compilation cache: auto ($MVDT_JAX_CACHE_DIR or ~/.cache/mvdt_jax/xla), a folder, or null (off)

hydra:
  searchpath:  # the camera presets are package data (mvdt_jax/data/camera/)
    - pkg://mvdt_jax.data
  run:
    dir: outputs/sweep/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/sweep/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:
    loggers:         # keep library INFO chatter (backend probing, font cache) out of the log
      jax: {level: WARNING}
      matplotlib: {level: WARNING}
