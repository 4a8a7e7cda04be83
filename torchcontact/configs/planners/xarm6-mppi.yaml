# SDF-guided MPPI over the xArm6's joint velocities (the seed's Task B planner).
name: mppi
mppi:
  num_samples: 128     # p95 latency <= 50 ms per control step on 2 cores (BENCHMARKS.md)
  horizon: 20           # steps of the task's dt (0.05 s): 1 s
  temperature: 0.1
  noise_sigma: 0.4      # rad/s per joint
  spline: linear
  num_knots: 5
  iterations: 2
  anneal: true
  seed: 0
costs: {}               # PushingCostConfig: the object and the tip's planar path
arm_costs: {}           # ArmCostConfig: joints, uprightness, tip height, link clearance, limits
