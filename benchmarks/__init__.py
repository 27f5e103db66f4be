"""geoquad-jax benchmarks: ``python -m benchmarks all|quick|<name>`` from the repository root.

Each benchmark module defines ``run(cfg) -> dict`` (figures, JSON-able) and ``table(res) -> str``
(Markdown).  ``all`` regenerates benchmarks/RESULTS.md, results.json and rate_vs_batch.png.
"""
