# GCS-guided MPPI: GCS plans the contact modes and the object and finger trajectories; MPPI tracks
# them with crisp-mppi's hybrid reward J = alpha J_plan + (1 - alpha) J_SDF.
name: gcs-mppi
gcs:                     # GCSConfig's defaults are the offline planner's; a re-plan in the loop is lighter:
  contact_knots: 4       # knots per contact mode
  candidates: 3          # paths rounded per re-plan
  restriction_starts: false  # rounding from the graph's values alone
  rounding_retries: 0    # one start per candidate
  polish_starts: 0       # no polishing of large-gap plans
  fallback_copies: 0     # no second, two-layer graph when no candidate rounds: J_SDF drives until the next re-plan
  tight_bound: false     # no second, tight relaxation: the loop uses the plan, not its certificate
  ranked_paths: 0        # only the flows' candidates
  solver_tol: 1.0e-6     # the relaxation's tolerance
  rotation_min_norm: 0.0
  crisp:                 # the rounding's CRISPConfig, as validated in MuJoCo:
    max_iterations: 300
    exact_bounds: false  # the bound rows penalised
    qp_solver: clarabel
    rescue_proximal: 0.0
