name: esa_tetra3
# ESA tetra3 test frames: FLIR Blackfly S (IMX265, 2x2 binned) + 35 mm f/1.9, 1024 x 768 px, ~11.4 deg.
# Fitted to the development frames (results/tables/camera_calibration.md, python
# experiments/camera_calibration.py): detections per frame and the fraction a catalog of each depth holds.
# Fields: mvdt_jax.Camera (size, FOV, k1) and mvdt_jax.camera_sim.Detector (units in the names; magnitudes are instrumental, about V).
width_px: 1024
height_px: 768
fov_deg: 11.4                # horizontal, of the pinhole (before k1)
detect_mag50: 7.75           # 50 % detection (fitted)
detect_width_mag: 0.15       # logistic width (fitted with the magnitude and colour scatter)
mag_noise: 0.1               # Gaussian instrumental-magnitude scatter
colour_coeff: -0.3           # an unfiltered silicon sensor: red stars look brighter than their V
centroid_noise_px: 0.15      # at centroid_ref_mag: of the order of the fit residuals on the real frames
centroid_ref_mag: 6.0
centroid_noise_min_px: 0.05
centroid_noise_max_px: 1.0
k1: 0.0                      # radial distortion, radius in half-widths (not yet measured)
false_rate: 10.0             # false detections per frame (fitted: detections near no catalog star)
merge_px: 3.0                # detections closer than this are one blob
max_detections: 60           # the extraction keeps the brightest 60 (conf/real_frames.yaml max_sources)
