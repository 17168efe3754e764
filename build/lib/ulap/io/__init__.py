"""File formats: observation keys, MCAP episodes, typed CSV tables, rerun recordings."""
