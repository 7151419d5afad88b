# @package _global_
# The corners of Table 3's block, sigma x phi in {0,2}^2 (4 cells): the sensor-protocol grid
# (results/tables/sensor.md) and the cells of the improved-mode ablation.
sigma: [0, 2]
phi: [0, 2]
cells: product
