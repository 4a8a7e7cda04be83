# CRISP-guided MPPI for the xArm6: the hybrid reward around a CRISP plan of the cube and the tip.
name: crisp-mppi
mppi:
  num_samples: 256     # samples per problem (real time with compile: true, xarm6-crisp-mppi-realtime)
  horizon: 20
  noise_sigma: 0.4      # rad/s per joint
  num_knots: 5
  iterations: 2
costs:
  approach_path: straight  # as validated on the arm
arm_costs: {}
crisp:
  replan_iterations: 5   # SQP iterations a warm-started re-plan may take
  replan_async: true     # re-plans solved in the background, taken up replan_delay steps later
  goal_weight: 4.0       # the plan's cost of a goal error of one tolerance
  approach_under_plan: always  # as measured for the arm
  crisp:                 # the re-plans' CRISPConfig, as validated in MuJoCo:
    exact_bounds: false  # the bound rows penalised
    qp_solver: clarabel
    rescue_proximal: 0.0
