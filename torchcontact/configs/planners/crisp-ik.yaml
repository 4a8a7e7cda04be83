# The seed's CRISP + IK baseline: the pusher follows CRISP's contact points (IK of a point pusher
# is the identity; the arm's is the tracker's resolved rates).
name: crisp-ik
crisp:
  crisp:                 # the re-plans' CRISPConfig, as validated in MuJoCo:
    exact_bounds: false  # the bound rows penalised
    qp_solver: clarabel
    rescue_proximal: 0.0
