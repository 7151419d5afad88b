name: generic
# A generic star tracker: 1024 x 1024 px, 12 deg square field. Equal to camera_sim.GENERIC_CAMERA with Detector()'s defaults.
# INITIAL GUESSES (a round, middle-of-the-road camera), not fitted to any frame.
# Fields: mvdt_jax.Camera (size, FOV, k1) and mvdt_jax.camera_sim.Detector (units in the names; magnitudes are instrumental ~ V).
width_px: 1024
height_px: 1024
fov_deg: 12.0                # horizontal, of the pinhole (before k1)
detect_mag50: 6.5            # 50 % detection
detect_width_mag: 0.25       # logistic width of P(detect)
mag_noise: 0.1               # Gaussian instrumental-magnitude scatter
colour_coeff: 0.0            # instrumental magnitude = V at every colour
centroid_noise_px: 0.1       # at centroid_ref_mag
centroid_ref_mag: 5.0
centroid_noise_min_px: 0.02
centroid_noise_max_px: 1.0
k1: 0.0                      # radial distortion, radius in half-widths
false_rate: 1.0              # mean false detections per frame
merge_px: 2.0                # detections closer than this are one blob
max_detections: 64           # brightest detections kept
