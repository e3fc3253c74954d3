"""Benchmark modules: each defines ``run(quick: bool) -> list[Row]``; ``halo_bench`` runs them."""
