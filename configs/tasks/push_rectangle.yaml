name: push_rectangle
object: {shape: box, size: [0.16, 0.06], height: 0.05, mass: 0.8, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [0.0, -0.08]}
goal: [0.25, 0.1, -0.6]
tolerance: {position: 0.02, orientation: 0.1}
time_limit: 20.0
