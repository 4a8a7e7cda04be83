# push_box with the object's geometry from data/meshes/box.obj and its trained neural SDF:
# the same task as push_box.yaml, to compare the learned SDF with the analytic one.
name: push_box_neural
object: {shape: mesh, path: ../../data/meshes/box.obj, sdf: neural, checkpoint: ../../data/sdf/box_2d.pt,
         height: 0.05, mass: 1.0, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [-0.12, 0.0]}
goal: [0.3, 0.1, 0.5]
tolerance: {position: 0.02, orientation: 0.1}
time_limit: 20.0
