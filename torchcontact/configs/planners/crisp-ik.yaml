# The seed's CRISP + IK baseline: the pusher follows CRISP's contact points (IK of a point pusher
# is the identity; the arm's lives in the xArm6 issue).
name: crisp-ik
crisp:
  horizon: 30
  dt: 0.1
  object_speed: 0.5
  replan_distance: 0.03
  replan_angle: 0.25
  replan_min: 10         # control steps between plans at least (0.5 s)
  replan_every: 40
  crisp:                 # CRISPConfig: the bound rows penalised; with exact bounds crisp-ik did worse in
    exact_bounds: false  # MuJoCo (Tee 18/20 against 19/20, slower to the goal on 4 of 6 tasks; BENCHMARKS.md)
    qp_solver: clarabel  # as validated in MuJoCo
    rescue_proximal: 0.0  # the rescue's proximal term not re-run in MuJoCo
