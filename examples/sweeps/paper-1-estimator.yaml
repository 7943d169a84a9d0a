# The load estimator under everything at once: paper-1's two agents with the plant's bar
# 30 % lighter or heavier than the model (0.28 or 0.52 kg against 0.4), measurement noise of
# 1e-3 on every state (10 seeds each), and a sideways push of 20 % of the bar's weight
# from t = 10 s. The table's mass_estimate_error_half_way column is the filter's error when
# the bar is half way to its goal.
#   coopmpc sweep examples/sweeps/paper-1-estimator.yaml --workers 2
scenario: paper-1
solver: rti
changes:
  controller.estimator: {}
  plant.measurement_noise: {pose: 1.0e-3, velocity: 1.0e-3, joints: 1.0e-3}
  plant.disturbance: {wrench: [0.0, 0.7848, 0.0, 0.0, 0.0, 0.0], start: 10.0}
axes:
  - field: plant.object.mass
    values: [0.28, 0.52]
  - field: plant.measurement_noise.seed
    values: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
case_time_limit: 900
