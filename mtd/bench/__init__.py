"""Benchmarks: ``python -m mtd.bench NAME [options]``.

Each benchmark is a module ``mtd.bench.NAME`` with ``main(argv) -> int`` that prints its figures
(they are not timed tests). Compare within one run (ratios against a baseline measured in the
same process), since our machines are shared and noisy. Figures and the machine they came from
are recorded in ``docs/benchmarks.md``.
"""

BENCHMARKS = ("env", "replay", "learner", "system", "strategies", "training", "peer")
