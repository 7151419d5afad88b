# experiments/camera_calibration.py: the development frames of each camera preset (conf/camera/<name>.yaml),
# measured to fit that preset. Camera -> file pattern (relative to ../shared/data/real_frames) and
# horizontal FOV (deg). (This list was the `cameras` block of conf/real_frames.yaml, which now finds its
# frames by scanning folders.)
cameras:
  esa_tetra3: {pattern: "esa_tetra3/*.tiff", fov_deg: 11.4}
  openstartracker: {pattern: "openstartracker/img*.png", fov_deg: 6.1}
