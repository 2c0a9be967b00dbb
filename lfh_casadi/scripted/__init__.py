"""The scripted operator and annotator, and synthetic flights (demo, tests, benchmarks)."""
