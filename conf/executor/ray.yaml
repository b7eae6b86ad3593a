kind: ray
address: null          # null = start a local Ray; "auto" or "ray://host:10001" for a cluster
workers: null
