"""singer: a reproducible, cached training pipeline for language-conditioned drone navigation.

Two halves that never import each other: the pipeline engine (`singer.pipeline`, `singer.store`)
and the robotics library (`singer.sim`, `singer.expert`, `singer.perception`, `singer.policy`,
`singer.learn`, `singer.report`). `stages/` is the only glue.
"""

import os

__version__ = "0.1.0"

# Bitwise-repeatable BLAS. torch's CPU matrix products run in oneMKL, whose default mode may
# pick code paths by memory alignment and resize its thread team at run time (its guide's
# reproducibility conditions ask for CNR and MKL_DYNAMIC=FALSE), so two processes given the
# same inputs could differ in the last bit of a float: seen once in CI, one DAgger round's
# weights between two runs of the same sub-step. CNR "AUTO" keeps the CPU's own code branch, so
# results here are the same bits as before; "STRICT" would also drop the thread-count
# dependence, but changes the bits and we fix thread counts anyway. MKL reads these when it
# loads, so they are set before anything imports torch; a value the user set is kept.
REPRODUCIBLE_MATH_ENV = {"MKL_CBWR": "AUTO", "MKL_DYNAMIC": "FALSE", "OMP_DYNAMIC": "FALSE"}
for _name, _value in REPRODUCIBLE_MATH_ENV.items():
    os.environ.setdefault(_name, _value)
