# push_tee with the object's geometry from data/meshes/tee.obj and its trained neural SDF:
# the same task as push_tee.yaml, to compare the learned SDF with the analytic one.
name: push_tee_neural
object: {shape: mesh, path: ../../data/meshes/tee.obj, sdf: neural, checkpoint: ../../data/sdf/tee_2d.pt,
         height: 0.04, mass: 0.5, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [0.0, -0.12]}
goal: [0.1, 0.15, 0.785398]
tolerance: {position: 0.02, orientation: 0.1}
time_limit: 30.0
