kind: local
workers: 1
