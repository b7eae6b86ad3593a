kind: room
seed: 0
density: 1.0
path: null
yaml: null
