# Not used to tune anything: a check that the planners carry over to shapes and goals they were not tuned on.
name: push_pentagon
object: {shape: polygon, vertices: [[0.06, 0.0], [0.0185, 0.057], [-0.0485, 0.0353], [-0.0485, -0.0353], [0.0185, -0.057]],
         height: 0.04, mass: 0.6, friction: 0.4}
robot: {kind: pusher, radius: 0.008, friction: 0.4, max_speed: 0.3}
start: {object: [0.05, -0.05, 0.3], robot: [-0.1, -0.1]}
goal: [-0.15, 0.2, -0.8]
tolerance: {position: 0.02, orientation: 0.15}
time_limit: 25.0
