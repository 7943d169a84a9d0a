# A grid: the sphere's x position (5 values) times the prediction horizon (3 values), 15
# cases. The horizon changes what is compiled (one compile per horizon, before the cases
# start); the sphere's position is a runtime parameter and shares it.
#   coopmpc sweep examples/sweeps/paper-1-grid.yaml
scenario: paper-1
solver: rti
axes:
  - field: obstacles.0.center
    values: [[3, 5, 1], [4, 5, 1], [5, 5, 1], [6, 5, 1], [7, 5, 1]]
  - field: controller.horizon
    values: [0.3, 0.5, 0.8]
