"""Command-line tools of `ulap` beside the engine's run/status/verify/show/gc."""
