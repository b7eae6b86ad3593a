kind: local
workers: null          # null = the number of CPUs
