# experiments/camera_calibration.py: the development frames of each camera preset
# (mvdt_jax/data/camera/<name>.yaml), measured to fit that preset. Camera -> file pattern (relative to
# ../shared/data/real_frames) and horizontal FOV (deg): these frames by name, as the presets were fitted
# to them (conf/real_frames.yaml finds its frames by scanning folders).
cameras:
  esa_tetra3: {pattern: "esa_tetra3/*.tiff", fov_deg: 11.4}
  openstartracker: {pattern: "openstartracker/img*.png", fov_deg: 6.1}
