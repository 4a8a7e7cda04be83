# GCS-guided MPPI: GCS plans the contact modes and the object and finger trajectories; MPPI tracks
# them with crisp-mppi's hybrid reward J = alpha J_plan + (1 - alpha) J_SDF.
name: gcs-mppi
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
  # the approach to the pushing point measured round the object (as mppi and crisp-mppi): with the
  # stall handover below, J_SDF no longer stalls on the Tee's far side
  approach_path: around
crisp:                   # the reference grid and re-planning (CRISPPlanConfig fields)
  horizon: 80            # 8 s of 0.1 s knots
  dt: 0.1
  replan_distance: 0.03
  replan_angle: 0.25
  replan_min: 40         # control steps (2 s): GCS re-plans seldom
  replan_every: 100
  alpha: 0.5
  handover_distance: 0.03
  handover_angle: 0.3
  approach_under_plan: when_blocked
  # after 2 s (40 steps) without 1 cm of progress J_SDF alone drives that problem: a held plan whose first
  # contact the pusher does not reach stalled every unseen-pentagon trial (0/3; now 3/3, box and Tee 20/20)
  stall_steps: 40
  stall_progress: 0.01
  track: 10.0
  contact: 5.0
gcs:
  contact_knots: 4
  contact_time: 2.0      # s per contact mode
  free_knots: 2
  free_time: 1.0
  candidates: 3
  # rounding from the graph's values alone, as validated in MuJoCo (the restriction's starts cost one
  # more SDP per candidate at every re-plan)
  restriction_starts: false
  # one start per candidate, as validated in MuJoCo: the extra starts and retries lowered the offline
  # benchmark's gap (27.2 -> 24.9 % mean) at about 2.4x the rounding time, which a re-plan pays in the loop
  rounding_retries: 0
  # no polishing of large-gap plans, as validated in MuJoCo (it would lengthen every such re-plan)
  polish_starts: 0
  # no second, two-layer graph when a re-plan's candidates fail to round: J_SDF drives until the next
  # re-plan, as validated in MuJoCo (the deeper graph's relaxation and rounding would stall that re-plan)
  fallback_copies: 0
  # no second, tight relaxation for the bound: the loop uses the plan, not its certificate
  tight_bound: false
  # only the flows' candidates, as validated in MuJoCo (ranking the one-push paths costs an SDP per path)
  ranked_paths: 0
  solver_tol: 1.0e-6     # as validated in MuJoCo (the default 1e-7 gives truer bounds, not other plans' execution)
  rotation_min_norm: 0.0
  crisp:                 # the rounding's CRISPConfig, as validated in MuJoCo (the bound rows penalised)
    max_iterations: 300
    exact_bounds: false
    qp_solver: clarabel  # as validated in MuJoCo
    rescue_proximal: 0.0  # the rescue's proximal term not re-run in MuJoCo
