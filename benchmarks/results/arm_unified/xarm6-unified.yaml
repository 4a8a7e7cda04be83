# The arm's MPPI settings with the pusher's crisp-mppi crisp section (as run, in today's field names).
name: crisp-mppi
mppi:
  num_samples: 256
  horizon: 20
  noise_sigma: 0.4
  num_knots: 5
  iterations: 2
costs:
  approach_path: straight
arm_costs: {}
crisp:
  stall_steps: 40          # (the default now)
  revivals: 1
  replan_iterations: 5
  replan_async: true
  replan_queue: true
  contact_frame: object
  window_wait_factor: 3
  goal_while_waiting: false
  crisp:
    exact_bounds: false
    qp_solver: clarabel
    rescue_proximal: 0.0
