"""The lab: training, evaluation, benchmarks, soak, fuzzing and the process harness.

Nothing in :mod:`dvlbridge` imports this package; it imports the product.
"""
