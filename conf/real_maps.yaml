# mvdt-jax real star maps (experiments/real_maps.py): the eight contest maps (2019 China Post-Graduate
# Mathematical Contest in Modeling, problem B) identified in both modes, checked by their residuals and
# against tetra3rs; writes ${out_dir}/{summary.md,summary.csv,summary.json,<map>.csv,<map>.png}.
#   python experiments/real_maps.py                          # all eight maps -> results/real/
#   python experiments/real_maps.py maps=[xingtu01] out_dir=/tmp/real peer=none
defaults:
  - _self_

# map name -> field of view (square side, deg) and frame width (px): docs/ALGORITHM.md §2 / the contest's attachment 1
frames:
  xingtu01: {fov: 12.0, width_px: 512}
  xingtu02: {fov: 12.0, width_px: 512}
  xingtu03: {fov: 12.0, width_px: 512}
  xingtu04: {fov: 12.0, width_px: 512}
  xingtu05: {fov: 12.0, width_px: 512}
  xingtu06: {fov: 12.0, width_px: 512}
  xingtu07: {fov: 20.0, width_px: 1024}
  xingtu08: {fov: 20.0, width_px: 1024}
maps: all              # all (every key of frames) or a list of names, e.g. [xingtu01, xingtu03]
maps_dir: null         # folder of <map>.csv; null = the package copy (mvdt_jax/data/contest2019/star_maps)
modes: [improved, faithful]   # the first one gets the figure and the ids columns without a suffix
catalog: contest2019   # guide catalog for MVDT-SI
lambda: N              # reference stars: N (all) or an integer
seed: 0
fit_centre: false      # false: optical centre at (W/2, W/2); the parity is the data set's (mirrored, mvdt_jax.contest)
repeats: 2             # solve each map this many times; time_s is the last (warm) one
compilation_cache: auto   # JAX's persistent compilation cache: auto ($MVDT_JAX_CACHE_DIR or ~/.cache/mvdt_jax/xla), a folder, or null
figures: true          # <map>.png like the paper's Figs. 10-13 (first mode)
peer: tetra3rs         # tetra3rs | none: independent solver for the agreement check
peer_catalog: hipparcos   # tetra3rs's catalog: hipparcos (HIP ids, mapped to contest ids) or contest2019
# tetra3rs keyword sets tried in turn until one solves: its defaults, a 100x looser false-positive budget
# (sparse fields, as its docs suggest), a 10x looser pattern edge-ratio tolerance (noisy centroids)
peer_attempts:
  - {}
  - {match_threshold: 1.0e-3}
  - {match_max_error: 0.01}
# a map the improved mode rejects is re-run with these identifier overrides, reported beside it
# (254 arcsec = 3 px at 12 deg / 512 px, the CLI's own warning level)
diagnose_overrides: {max_rms_arcsec: 254.0}
results_dir: results
out_dir: ${results_dir}/real

hydra:
  run:
    dir: outputs/real_maps/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
  job_logging:
    loggers:
      jax: {level: WARNING}
      matplotlib: {level: WARNING}
