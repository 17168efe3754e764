"""The ULAP predictor and its local path: model, frozen encoders, checkpoints, ensemble inference (paper §3, §4.4)."""
