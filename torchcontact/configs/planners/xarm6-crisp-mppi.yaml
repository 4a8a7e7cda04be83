# CRISP-guided MPPI for the xArm6: the hybrid reward around a CRISP plan of the cube and the tip.
name: crisp-mppi
mppi:
  num_samples: 256     # 20/20 in MuJoCo; at 128 14/20 (near misses); real time with compile: true (BENCHMARKS.md)
  horizon: 20
  temperature: 0.1
  noise_sigma: 0.4      # rad/s per joint
  spline: linear
  num_knots: 5
  iterations: 2
  anneal: true
  seed: 0
costs: {}
arm_costs: {}
crisp:
  horizon: 30
  dt: 0.1
  object_speed: 0.5
  replan_distance: 0.03
  replan_angle: 0.25
  replan_min: 10
  replan_every: 40
  # a re-plan: at most 5 SQP iterations from the previous plan, solved beside the loop and taken up
  # 10 control steps after it was asked for (20/20 in MuJoCo; blocking re-plans of 5 iterations
  # 19/20, of CRISP's own limit 19/20 with 0.5-6 s stalls: BENCHMARKS.md)
  replan_iterations: 5
  replan_async: true
  replan_delay: 10
  alpha: 0.5
  handover_distance: 0.03  # m and rad from the goal: J_SDF alone finishes the push
  handover_angle: 0.3
  # the plan's terminal cost per tolerance squared: CRISP's absolute 100 per m^2 left the 6 cm cube's
  # and the Tee's plans 0.5-6 cm short of a goal 2-5 cm away. With the stall handover (2 s without 1 cm
  # of progress: J_SDF alone) the Tee went from 12/20 to 14/20 (xarm6-mppi: 14/20), the cube stayed 20/20
  # (BENCHMARKS.md)
  goal_weight: 4.0
  stall_steps: 40
  stall_progress: 0.01
  approach_under_plan: always  # as measured for the arm (19/20)
  track: 10.0
  contact: 5.0
  crisp:                 # CRISPConfig: validated with the bound rows penalised; exact bounds not re-run for the arm
    exact_bounds: false
    qp_solver: clarabel  # as validated in MuJoCo
    rescue_proximal: 0.0  # the rescue's proximal term not re-run in MuJoCo
