"""Local-feature baselines that run on the same pairs as NeurHal."""
