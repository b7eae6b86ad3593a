# Room `family.index` of the generated family `family.seed` (singer.sim.family): the embedded
# room's parts, targets and queries in a drawn layout that passes the room checks.
#   scene=family scene.family.seed=3 scene.family.index=12
kind: family
seed: 0                 # the Gaussians' jitter and texture noise, as scene=room
density: 1.0
path: null
yaml: null
family:
  seed: 0
  index: 0
  size_m: [[6.5, 10.0], [5.0, 8.0], [2.7, 3.3]]
  obstacles: [1, 4]
  light: [0.75, 1.15]
  max_draws: 50
