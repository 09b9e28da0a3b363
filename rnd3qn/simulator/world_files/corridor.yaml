# A long hall split into three rooms by two partition walls whose doorways alternate sides, so
# the robot has to zig-zag; a pillar stands in each end room and a cylinder paces across the
# middle room. Format: docs/worlds.md (metres, radians).
name: corridor
arena:
  size: [7.0, 2.4]          # outer extent; inner faces at x = +-3.35, y = +-1.05
boxes:
  # Partition walls, 1.3 m long: each leaves a 0.8 m doorway on one side.
  - {center: [-1.2, 0.4], size: [0.15, 1.3]}    # doorway at the bottom (y < -0.25)
  - {center: [1.2, -0.4], size: [0.15, 1.3]}    # doorway at the top (y > 0.25)
cylinders:
  - {center: [-2.4, 0.5], radius: 0.15}
  - {center: [2.4, -0.5], radius: 0.15}
movers:
  # Paces back and forth across the middle room (a two-point loop).
  - radius: 0.12
    waypoints: [[0.0, -0.75], [0.0, 0.75]]
    speed: 0.12
spawn: [-2.8, 0.0, 0.0]
goals:
  first: [-2.0, -0.6]
  region:
    xmin: -3.2
    xmax: 3.2
    ymin: -0.9
    ymax: 0.9
    step: 0.1
    clearance: 0.25         # keeps goals off walls, partitions and pillars
    min_separation: 1.0     # the next goal differs by >= 1 m along x or y
