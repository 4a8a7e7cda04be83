# CRISP alone, open loop (torchcontact plan): the object-level contact plan that crisp-mppi and
# crisp-ik follow, with their plan settings (CRISPPlanConfig fields that shape the plan).
name: crisp
crisp:
  horizon: 30            # knots
  dt: 0.1                # s per knot
  object_speed: 0.5      # planned object speed bound, fraction of the pusher's
  detour_clearance: 0.02 # m: a plan blocked by an obstacle is also solved from guesses round it
  crisp:
    qp_solver: clarabel
