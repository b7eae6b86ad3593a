kind: ray
workers: 2
address: null
