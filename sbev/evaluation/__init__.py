"""Evaluation: suites, replays, metrics, baselines, reports (``sbev eval``)."""
