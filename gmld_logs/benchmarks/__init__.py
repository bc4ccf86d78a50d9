"""Registration benchmarks on data roots with ground truth: the pairs, the runs, comparisons."""
