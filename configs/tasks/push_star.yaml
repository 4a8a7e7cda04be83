# A shape no primitive describes: a five-pointed star prism from a mesh file, planned with its
# trained neural SDF (data/sdf/star_2d.pt; sdf: exact or grid use the mesh's footprint polygon).
name: push_star
object: {shape: mesh, path: ../../data/meshes/star.obj, sdf: neural, checkpoint: ../../data/sdf/star_2d.pt,
         height: 0.03, mass: 0.4, friction: 0.5}
robot: {kind: pusher, radius: 0.01, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [-0.1, 0.0]}
goal: [0.25, 0.08, 0.4]
tolerance: {position: 0.02, orientation: 0.15}
time_limit: 20.0
