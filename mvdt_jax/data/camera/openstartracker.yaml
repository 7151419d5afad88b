name: openstartracker
# openstartracker science camera (UBNanosatLab): 1392 x 1040 px, 15.777"/px, ~6.1 deg, 0.05 s exposure.
# Fitted to the development frames by results/tables/camera_calibration.md (python experiments/camera_calibration.py).
# Fields: mvdt_jax.Camera (size, FOV, k1) and mvdt_jax.camera_sim.Detector (units in the names; magnitudes are instrumental, about V).
width_px: 1392
height_px: 1040
fov_deg: 6.1                 # horizontal, of the pinhole (before k1)
detect_mag50: 6.9            # 50 % detection (fitted)
detect_width_mag: 0.15       # logistic width (fitted with the magnitude and colour scatter)
mag_noise: 0.15              # Gaussian instrumental-magnitude scatter (short, noisy exposures)
colour_coeff: -0.3           # an unfiltered silicon sensor: red stars look brighter than their V
centroid_noise_px: 0.2       # at centroid_ref_mag: of the order of the fit residuals on the real frames
centroid_ref_mag: 6.0
centroid_noise_min_px: 0.05
centroid_noise_max_px: 1.5
k1: 0.0                      # radial distortion, radius in half-widths (not yet measured)
false_rate: 3.5              # false detections per frame (fitted: detections near no catalog star)
merge_px: 3.0                # detections closer than this are one blob
max_detections: 60           # the extraction keeps the brightest 60 (conf/real_frames.yaml max_sources)
