# A cube pushes a cube past an obstacle to the goal (the seed's Task A).
name: push_cube_with_cube
object: {shape: box, size: [0.08, 0.08], height: 0.08, mass: 0.5, friction: 0.5}
robot: {kind: cube_pusher, radius: 0.02, friction: 0.3, max_speed: 0.3}
start: {object: [0.0, 0.0, 0.0], robot: [-0.1, 0.0]}
goal: [0.35, 0.0, 0.0]
tolerance: {position: 0.02, orientation: 0.15}
time_limit: 25.0
obstacles:
  - {shape: circle, radius: 0.04, height: 0.08, pose: [0.18, 0.1, 0.0]}
  - {shape: box, size: [0.06, 0.06], height: 0.08, pose: [0.2, -0.12, 0.3]}
