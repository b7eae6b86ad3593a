# The issue's example pipeline plus a few stages that exercise the engine in tests.
stages:
  make_numbers:
    run: stages.toy:make_numbers      # module:function, called as fn(ctx)
    code: [stages/toy.py]             # files or folders whose bytes enter the key
    params: [numbers]                 # config subtrees the stage may read
    outs:
      table: numbers.parquet          # output name -> file name
  square:
    run: stages.toy:square
    code: [stages/toy.py]
    params: [square]
    publish: reports/square           # outputs copied here after every run, ran or cached
    deps: [make_numbers.table]        # other stages' outputs: stage.out
    outs: {table: squares.parquet}
  train:
    foreach:                          # variants: name -> config overrides for that variant
      small: {model.width: 8}
      large: {model.width: 64}
    run: stages.toy:train
    params: [model]
    deps: [square.table]              # ${variant} in a dep is replaced by the variant name
    outs: {weights: weights.json}
  evaluate:
    desc: score each trained variant
    foreach: [small, large]
    run: stages.toy:evaluate
    code: [stages/toy.py]
    params: [evaluate]
    deps: [train@${variant}.weights, square.table]
    outs: {score: score.json}
  compare:
    run: stages.toy:compare
    code: [stages/toy.py]
    deps: [evaluate@*.score]
    outs: {table: compare.json}
  rounds:
    run: stages.toy:rounds
    code: [stages/toy.py]
    params: [rounds]
    deps: [make_numbers.table]
    outs: {final: final.json}
