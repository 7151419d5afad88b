# mvdt-jax real camera frames (experiments/real_frames.py): images -> sep centroids -> MVDT-SI (improved,
# physical parity, automatic catalog depth) -> attitude and WCS, checked against astrometry.net's WCS and
# cedar-solve on the same centroids; writes ${out_dir}/{summary.md,summary.json,<frame>.png}.
#   python experiments/real_frames.py                     # -> results/real_frames/
#   python experiments/real_frames.py peer=none out_dir=/tmp/rf false_positive.random_sets=20
defaults:
  - _self_

data_dir: null          # folder with esa_tetra3/ and openstartracker/; null = ../shared/data/real_frames
cameras:                # camera -> file pattern (relative to data_dir), horizontal FOV (deg), references
  esa_tetra3: {pattern: "esa_tetra3/*.tiff", fov_deg: 11.4, astrometry_net: false}
  openstartracker: {pattern: "openstartracker/img*.png", fov_deg: 6.1, astrometry_net: true}
catalog: hipparcos
mag_limit: auto         # auto (mvdt_jax.solve.auto_mag_limit) or a V limit
mode: improved
parity: physical
extraction: {threshold_sigma: 5.0, min_area_px: 5, max_sources: 60}
fov_errors: [-0.02, 0.02]   # every camera solved again with its FOV off by these fractions
wrong_fovs: [0.8, 1.25]     # ... and with a wrong FOV (these factors): each frame must come back not identified
same_star_arcsec: 10.0  # a label and a reference star closer than this are the same star
match_px: 2.0           # a reference's field star and one of our centroids closer than this are one detection
peer: cedar             # cedar (cedar-solve in .venv-cedar or $MVDT_CEDAR_PYTHON) | none
repeats: 3              # timed repeats of the batch and of the Solver path (medians reported)
false_positive: {random_sets: 200, seed: 0}
figures: true
compilation_cache: null   # off: the times are of this run's own compilation
results_dir: results
out_dir: ${results_dir}/real_frames

hydra:
  run:
    dir: outputs/real_frames/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
  job_logging:
    loggers:
      jax: {level: WARNING}
      matplotlib: {level: WARNING}
