# A grid with Monte Carlo draws at each point: paper-2's three agents with measurement
# noise of 0, 1e-3 and 3e-3 on the object's pose, and at each level 10 seeded draws of the
# plant's object mass (+-30 %) and of the noise's own seed; the load estimator on.
#   coopmpc sweep examples/sweeps/paper-2-noise.yaml --workers 2
scenario: paper-2
solver: rti
changes:
  controller.estimator: {}
draws: 10
axes:
  - field: plant.measurement_noise.pose
    values: [0.0, 1.0e-3, 3.0e-3]
  - field: plant.object.mass
    uniform: [0.42, 0.78]
  - field: plant.measurement_noise.seed
    choice: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
