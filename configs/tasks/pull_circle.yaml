# The goal lies on the pusher's side of the circle: there is no adhesion, so the pusher must go
# around the disk and push it back.
name: pull_circle
object: {shape: circle, radius: 0.05, height: 0.05, mass: 0.5, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [-0.1, 0.0]}
goal: [-0.2, 0.0, 0.0]
tolerance: {position: 0.02, orientation: 3.1416}
time_limit: 25.0
