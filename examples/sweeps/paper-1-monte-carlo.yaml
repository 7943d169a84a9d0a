# Monte Carlo: how often does paper-1's team arrive when the sphere stands somewhere else,
# is another size, and the object is heavier or lighter than the controller's model thinks?
#   coopmpc sweep examples/sweeps/paper-1-monte-carlo.yaml --out runs/paper-1-monte-carlo
# Case k draws from numpy.random.default_rng([seed, k]): 'draws: 40' runs the first 40 of
# these 200 cases exactly.
scenario: paper-1
solver: rti
draws: 200
seed: 1
axes:
  - field: obstacles.0.center        # near the straight path from (0, -2.2) to (10, 10)
    uniform: [[3.0, 3.0, 1.0], [7.0, 7.0, 1.0]]
  - field: obstacles.0.semi_axes     # a sphere of radius 1, 1.5 or 2 m
    choice: [[1.0, 1.0, 1.0], [1.5, 1.5, 1.5], [2.0, 2.0, 2.0]]
  - field: plant.object.mass         # the plant's object within +-20 % of the model's 0.4 kg
    uniform: [0.32, 0.48]
case_time_limit: 600
