# A 6 x 6 m warehouse: three shelf rows with 0.9 m aisles, a cross aisle to the west, a loading
# zone to the east with a pallet set at an angle, two columns by the east wall, and a cart that
# circles the middle shelf row. Goals are fixed pick stations. Format: docs/worlds.md.
name: warehouse
arena:
  size: [6.0, 6.0]          # inner faces at +-2.85
boxes:
  # Shelf rows, 3.0 x 0.5 m, 0.8 m tall: x from -1.8 to 1.2.
  - {center: [-0.3, 1.4], size: [3.0, 0.5], height: 0.8}
  - {center: [-0.3, 0.0], size: [3.0, 0.5], height: 0.8}
  - {center: [-0.3, -1.4], size: [3.0, 0.5], height: 0.8}
  # A pallet in the loading zone, turned about 29 degrees.
  - {center: [2.1, -2.1], size: [0.6, 0.8], yaw: 0.5, height: 0.3}
cylinders:
  - {center: [2.4, 1.2], radius: 0.1, height: 1.0}
  - {center: [2.4, -1.0], radius: 0.1, height: 1.0}
movers:
  # A cart going round the middle shelf row through the two aisles next to it.
  - radius: 0.12
    height: 0.4
    waypoints: [[-2.2, 0.7], [1.6, 0.7], [1.6, -0.7], [-2.2, -0.7]]
    speed: 0.15
spawn: [2.2, 0.0, 1.5708]   # in the loading zone, facing north
goals:
  first: [2.3, 2.3]
  list:                      # pick stations
    - [2.3, 2.3]
    - [0.0, 2.3]
    - [-2.3, 2.3]
    - [-2.3, 0.0]
    - [-2.3, -2.3]
    - [0.0, -2.3]
    - [-0.3, 0.7]
    - [-0.3, -0.7]
    - [1.8, -1.2]
  no_repeat: true
