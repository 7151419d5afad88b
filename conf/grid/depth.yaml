# @package _global_
# protocol=camera: guide catalog depth (Hipparcos to V <= depth) x the camera's 50 % detection limit.
# sigma and phi stay 0: the camera model makes its own false and missing stars.
#   python experiments/sweep.py -m protocol=camera catalog=hipparcos grid=depth mode=faithful,improved
sigma: [0]
phi: [0]
cells: product
depths: [5.5, 6.0, 6.5, 7.0, 7.5, 8.0]
limits: [6.0, 6.5, 7.0, 7.5, 8.0]
