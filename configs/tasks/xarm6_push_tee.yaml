# The Push-T block pushed by the xArm6's stick end effector (1 px = 1 mm, pose of its centroid).
name: xarm6_push_tee
object: {shape: tee, scale: 0.001, height: 0.04, mass: 0.5, friction: 0.5}
robot:
  kind: xarm6
  base: [-0.45, 0.0, 0.0, 0.0]  # x, y, z (m), yaw (rad)
  radius: 0.012
  stick_length: 0.18
  friction: 0.3
  max_speed: 0.24
  joint_speed: 1.5
start: {object: [0.0, 0.0, 0.0], robot: [0.0, -0.12]}
goal: [0.08, 0.12, 0.785398]
tolerance: {position: 0.02, orientation: 0.1}
time_limit: 30.0
