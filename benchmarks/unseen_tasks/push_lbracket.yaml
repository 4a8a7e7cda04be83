# Not used to tune anything: a check that the planners carry over to shapes and goals they were not tuned on.
name: push_lbracket
object: {shape: mesh, path: ../../data/meshes/l_bracket.obj, sdf: neural, checkpoint: ../../data/sdf/l_bracket_2d.pt,
         height: 0.04, mass: 0.5, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [0.0, -0.12]}
goal: [0.1, 0.25, 1.2]
tolerance: {position: 0.02, orientation: 0.15}
time_limit: 25.0
