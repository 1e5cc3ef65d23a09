"""Planning: the cross-entropy method, the deep-MPVIC planner with its costs, and the paper's
presets."""
