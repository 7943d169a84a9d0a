# A Monte Carlo study of paper-1: where the sphere stands, how large it is, and how heavy
# the object really is (the plant's mass within +-20 % of the model's 0.4 kg).
#   coopmpc sweep examples/sweep-paper-1.yaml --out runs/sweep-paper-1
scenario: paper-1
solver: rti
draws: 200
seed: 1
axes:
  - field: obstacles.0.center        # the sphere's centre, near the straight path
    uniform: [[3.0, 3.0, 1.0], [7.0, 7.0, 1.0]]
  - field: obstacles.0.semi_axes     # a sphere of radius 1-2 m (one number per axis: all three drawn alike below)
    choice: [[1.0, 1.0, 1.0], [1.5, 1.5, 1.5], [2.0, 2.0, 2.0]]
  - field: plant.object.mass         # the plant's object; the controller keeps its model's 0.4 kg
    uniform: [0.32, 0.48]
case_time_limit: 600
