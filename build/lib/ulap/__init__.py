"""VLA-ULAP method library: predictor, encoders, schedulers, simulation tasks and teachers,
policy client/server, baselines, metrics and costs. Knows nothing about the pipeline engine."""
