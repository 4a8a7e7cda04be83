name: push_box
object:
  shape: box
  size: [0.1, 0.1]      # full side lengths, m
  height: 0.05
  mass: 1.0
  friction: 0.5         # object-table
robot:
  kind: pusher
  radius: 0.01
  friction: 0.3         # pusher-object
  max_speed: 0.3
start:
  object: [0.0, 0.0, 0.0]
  robot: [-0.12, 0.0]
goal: [0.3, 0.1, 0.5]
tolerance: {position: 0.02, orientation: 0.1}
time_limit: 20.0
obstacles: []
