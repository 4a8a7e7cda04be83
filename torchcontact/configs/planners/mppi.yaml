# SDF-guided MPPI over pusher velocities (the seed's robot-level planner): MPPIConfig's and
# PushingCostConfig's defaults.
name: mppi
