# The Push-T block at 1 px = 1 mm (a 120 x 30 bar on a 30 x 90 stem), pose of its centroid.
name: push_tee
object: {shape: tee, scale: 0.001, height: 0.04, mass: 0.5, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [0.0, -0.12]}
goal: [0.1, 0.15, 0.785398]
tolerance: {position: 0.02, orientation: 0.1}
time_limit: 30.0
