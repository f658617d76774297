"""Developer tools over finished runs: the benchmarks (``bench``) and the paper's tables (``tables``)."""
