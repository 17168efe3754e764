"""Training ULAP: examples, episode-level splits, normalization statistics, the trainer (paper §3, App. B)."""
