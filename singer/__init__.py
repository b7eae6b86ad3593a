"""singer: a reproducible, cached training pipeline for language-conditioned drone navigation.

Two halves that never import each other: the pipeline engine (`singer.pipeline`, `singer.store`)
and the robotics library (`singer.sim`, `singer.expert`, `singer.perception`, `singer.policy`,
`singer.learn`, `singer.report`). `stages/` is the only glue.
"""

__version__ = "0.1.0"
