# SDF-guided MPPI over pusher velocities (the seed's robot-level planner).
name: mppi
mppi:
  num_samples: 512
  horizon: 30           # steps of the task's dt (0.05 s): 1.5 s
  temperature: 0.1      # scale-free: costs are normalised by their mean excess over the best sample
  noise_sigma: 0.15     # m/s per axis
  spline: linear
  num_knots: 6
  iterations: 3
  anneal: true          # DIAL-MPC noise schedule: fine moves near the goal need it
  seed: 0
costs:                 # PushingCostConfig defaults otherwise; e.g. {approach: 5.0, goal_terminal: 20.0}
  approach_path: around  # circle round the object to the pushing point (push_tee 15/20 -> 20/20, BENCHMARKS.md)
