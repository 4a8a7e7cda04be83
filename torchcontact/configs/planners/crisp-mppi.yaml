# CRISP-guided MPPI: the seed's hybrid reward J = alpha J_CRISP + (1 - alpha) J_SDF. CRISPPlanConfig's
# defaults but for these (docs/design/crisp_mppi.md says why each rule exists).
name: crisp-mppi
crisp:
  revivals: 1            # J_SDF idle near the goal, outside the tolerance: one fresh plan
  replan_iterations: 5   # SQP iterations a warm-started re-plan may take
  replan_async: true     # re-plans solved in the background, taken up replan_delay steps later
  replan_queue: true     # each problem's re-plan queues: a batch runs each trial as it would alone
  contact_frame: object  # the plan's contact is a point of the body, read on the real object (engagement, J_CRISP)
  window_wait_factor: 3  # the reference waits while the pusher travels to the plan's contact, three straight trips ...
  goal_while_waiting: false  # ... and J_SDF's goal term waits with it
  with_obstacles:        # in scenes with obstacles only
    stall_replans: 1     # a stalled problem gets one fresh plan before J_SDF takes over
