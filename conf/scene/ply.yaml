# A 3DGS PLY trained elsewhere (splatfacto, the reference 3DGS code) plus its metadata YAML.
kind: ply
path: ???              # scene=ply scene.path=/abs/path/scene.ply
yaml: ${with_suffix:${scene.path},.yaml}   # the metadata YAML; default: beside the PLY
labels: null           # per-Gaussian labels (.npy, values index the YAML's label_names) for a PLY without them
seed: 0
density: 1.0
