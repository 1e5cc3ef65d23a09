"""Jobs: the main job (Algorithm 1) with its held-out sets, the task evaluation, the comparison
with the baselines, their reports and figures, and the benchmarks' timing helpers."""
