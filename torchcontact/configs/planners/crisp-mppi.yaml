# CRISP-guided MPPI: the seed's hybrid reward J = alpha J_CRISP + (1 - alpha) J_SDF.
name: crisp-mppi
mppi:
  num_samples: 512
  horizon: 30
  temperature: 0.1
  noise_sigma: 0.15
  spline: linear
  num_knots: 6
  iterations: 3
  anneal: true
  seed: 0
costs:
  approach_path: around  # circle round the object to the pushing point (push_tee 17/20 -> 20/20, BENCHMARKS.md)
crisp:
  horizon: 30            # CRISP knots of 0.1 s: a 3 s object plan
  dt: 0.1
  object_speed: 0.5      # planned object speed <= half the pusher's top speed
  replan_distance: 0.03  # m of drift from the plan before CRISP plans again
  replan_angle: 0.25     # rad
  replan_min: 10         # control steps between plans at least (0.5 s)
  replan_every: 40       # control steps (2 s at 20 Hz)
  alpha: 0.5
  handover_distance: 0.03  # m and rad from the goal: J_SDF alone finishes the push
  handover_angle: 0.3
  stall_steps: 40        # control steps (2 s) without 1 cm of progress to the goal: J_SDF alone takes over (BENCHMARKS.md)
  stall_progress: 0.01
  revivals: 1            # J_SDF idle near the goal (2 mm in 2 s), outside the tolerance: one fresh plan, J_CRISP back (BENCHMARKS.md)
  replan_iterations: 5   # a warm-started re-plan stops after 5 SQP iterations ...
  replan_async: true     # ... solved in the background, taken up 10 control steps after it was asked for
  replan_delay: 10
  replan_queue: true     # a re-plan asked for when needed, others pending or not: a batch runs each trial as alone (BENCHMARKS.md)
  detour_clearance: 0.02  # m: a first plan blocked by an obstacle is also solved from guesses round it, either side (BENCHMARKS.md)
  approach_under_plan: when_blocked  # J_SDF's approach term routes the pusher round the object to the plan's contact (BENCHMARKS.md)
  engage_frame: object   # the plan's contact is a point of the body, tested on the object where it is ...
  contact_frame: object  # ... and J_CRISP's contact term measures it on each rollout's object (BENCHMARKS.md)
  window_waits: true     # MPPI's reference waits for the pusher to reach the plan's contact ...
  window_wait_factor: 3  # ... for three times the straight trip at top speed: the way round is longer (BENCHMARKS.md)
  goal_while_waiting: false  # ... and J_SDF's goal term waits with it
  track: 10.0
  contact: 5.0
  with_obstacles:        # in scenes with obstacles only (measured there alone, push_cube_with_cube; BENCHMARKS.md)
    stall_replans: 1     # a stalled problem gets one fresh plan (straight and detour guesses) before J_SDF takes over
  crisp:                 # CRISPConfig of the re-plans
    qp_solver: clarabel  # as validated in MuJoCo (PIQP, the solver's default: 20/20 on five tasks, 19/20 on the cube)
    # rescue_proximal: CRISPConfig's 1.0, validated in MuJoCo (20/20 on five tasks, the cube 18 -> 19/20; BENCHMARKS.md)
