"""The proof around the product: the lock-step bench and the fault matrix.

Imports run one way: `gateway` (what runs on the crane) <- `sim` (the simulated machine) <- `verification` <- the
tests and benchmarks. No `gateway` module imports this package except `gateway bench`'s command, lazily.
"""
