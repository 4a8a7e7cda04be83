# SDF-guided MPPI over the xArm6's joint velocities (the seed's Task B planner).
name: mppi
mppi:
  num_samples: 128     # samples per problem, for a 20 Hz loop on 2 cores
  horizon: 20           # steps of the task's dt (0.05 s): 1 s
  noise_sigma: 0.4      # rad/s per joint
  num_knots: 5
  iterations: 2
costs:                 # PushingCostConfig: the object and the tip's planar path
  approach_path: straight  # as validated on the arm
arm_costs: {}           # ArmCostConfig: joints, uprightness, tip height, link clearance, limits
