"""Per-item workers that the stages fan out over an executor: plain data in, plain data out."""
