"""Stand-in of ``GAM.perception``."""
