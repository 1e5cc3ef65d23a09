"""Data: the transition buffer, orbax checkpoints and the run directory (``rundir``: the one
place that writes and reads a run, ``load_model`` included)."""
