"""Stand-in of ``GAM.eval`` (the runner, the chunker and the evaluation loop)."""
