# A 3DGS reconstruction as its training tool wrote it (capture frame: ~0.2 m across, z up, origin on
# the plate), brought into a flight volume by this file alone. See SOURCE.md for what it is.
name: donut-scan
transform:
  quaternion: [0.9659258, 0.0, 0.0, 0.2588190]   # 30 degrees about the capture's z (up already)
  scale: 20.0                                     # 0.2 m -> a 4 m obstacle
  translation: [6.0, 4.0, 0.0]
crop: [[3.5, 1.5, -0.1], [8.5, 6.5, 2.0]]         # the donut and its plate; drops stray splats
background: donut
regions:                                          # three sectors of the ring's near side, each a target
  - {label: left of the donut, box: {center: [5.081, 4.919, 0.85], size: [2.0, 0.9, 2.4], yaw_deg: 135}}
  - {label: front of the donut, box: {center: [4.7, 4.0, 0.85], size: [2.0, 0.9, 2.4], yaw_deg: 180}}
  - {label: right of the donut, box: {center: [5.081, 3.081, 0.85], size: [2.0, 0.9, 2.4], yaw_deg: 225}}
collision_max_scale_m: 0.3                        # larger splats are soft edges, not walls
bounds: [[0.0, 0.0, 0.0], [10.0, 8.0, 3.0]]
start_regions:
  seen: [[0.8, 3.2, 1.0], [1.8, 4.8, 1.4]]
  unseen: [[0.6, 5.4, 1.0], [1.6, 6.6, 1.4]]
absent_queries: [red chair]
targets:                                          # centroids on the ring's outer face: a sector's mean lies inside it
  - {query: left of the donut, centroid: [4.586, 5.414, 0.85], r1: 1.5, r2: 0.45}
  - {query: front of the donut, centroid: [4.0, 4.0, 0.85], r1: 1.5, r2: 0.45}
  - {query: right of the donut, centroid: [4.586, 2.586, 0.85], r1: 1.5, r2: 0.45}
