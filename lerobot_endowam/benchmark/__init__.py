"""endowam-benchmark: the paper's tables and figures from trained checkpoints."""
