# The seed's Task B: an xArm6 pushes a cube on the table with a vertical stick end effector.
name: xarm6_push_cube
object:
  shape: box
  size: [0.06, 0.06]      # full sides, m
  height: 0.06
  mass: 0.3
  friction: 0.4           # object-table
robot:
  kind: xarm6
  base: [-0.42, 0.0, 0.0, 0.0]  # x, y, z (m), yaw (rad) of the arm's base on the table
  radius: 0.012           # the stick's spherical tip, m
  stick_length: 0.18      # flange to tip centre, m
  friction: 0.3           # tip-object
  max_speed: 0.24         # tip speed the planner allows, m/s (one model sub-step per 0.05 s at 1.2 cm)
  joint_speed: 1.5        # rad/s, MPPI's bound (the arm's limit is 3.14)
start:
  object: [0.0, 0.0, 0.0]
  robot: [-0.08, 0.0]     # tip (x, y); the joints follow by IK, stick vertical at half the cube's height
goal: [0.15, 0.08, 0.4]
tolerance: {position: 0.02, orientation: 0.15}
time_limit: 20.0
