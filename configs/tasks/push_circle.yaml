name: push_circle
object: {shape: circle, radius: 0.05, height: 0.05, mass: 0.5, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [-0.1, 0.0]}
goal: [0.3, 0.1, 0.0]
tolerance: {position: 0.02, orientation: 3.1416}   # a disk's orientation is not a goal
time_limit: 20.0
