# Not used to tune anything: a check that the planners carry over to shapes and goals they were not tuned on.
name: push_box_behind
object: {shape: box, size: [0.08, 0.12], height: 0.05, mass: 0.8, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [0.12, 0.0]}
goal: [0.25, 0.0, -1.0]
tolerance: {position: 0.02, orientation: 0.1}
time_limit: 25.0
